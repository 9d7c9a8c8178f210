#!/bin/bash
# The benchmark and table runs of one GPU call, each under its own timeout so that one
# slow step cannot cost the call's other results. Results go to $OUT/results.tgz (and,
# after every step, $OUT/partial.tgz, so a call cut short returns what was done);
# datasets go to /tmp/suite and tables to /tmp/t1 on the device machine, where a
# following call on the still-warm machine finds them.
#
#   source .whl/install.sh && STEPS="ds pre t1_speed t1_energy t1_wind cfg acc mat" LIMIT=570 \
#       bash benchmarks/gpu_session.sh
#
# STEPS (space-separated, run in order; the *ARGS variables are passed through):
#   gt       the GPU-marked tests (`python -m pytest -v -rA -m gpu tests`), log in $R/log_gt.txt
#   env      env throughput (ENVARGS replaces its batch list, e.g. "--batch 2556 4096")
#   acc      expert acceptance (ACCARGS)       cfg  every appendix configuration (CFGARGS)
#   mat      domain matrix (MATARGS)           ds   dataset suite timing, both round-1
#            schedules unless DSARGS="--schedule ..."; keeps /tmp/suite
#   jit      the expert under action noise (JITARGS)
#   em       one DuSkill policy under the current and v3's energy measures (EMARGS)
#   pre      pretraining throughput (PREARGS, e.g. "--fuse-heads 0 1")
#   sac      online SAC throughput (SACARGS)
#   sacw     sac twice in two processes sharing a fresh persistent compilation cache: cold
#            (into $R/cold) and with every program cached (into $R/warm)
#   sacab    sac twice in two fresh processes: the chunk program compiled in the first
#            chunk call (--ahead 0, into $R/ahead0), then beside init (--ahead 1, into
#            $R/ahead1), the A/B of run_online's compile overlap
#   sc       the SAC chunk program's trace and compile times alone, at sac.py's 50 envs and
#            10 evaluation episodes (SCARGS); sc_at0 gives autotuning's share
#   <step>_cb  any step with XLA's while loops and conditionals in CUDA graphs (the
#            kernel-launch latency's share), into $R/cb; e.g. ds_cb, env_cb, sac_cb, pre_cb
#   <step>_at0 any step with XLA's GPU autotuning off (its share of the compile), into $R/at0
#   t1       the Table-1 runner on every domain in one program (T1ARGS, e.g. "--methods
#            duskill --levels source"); t1_<domain> the same on one domain
#   t1s<N>   t1 with the DDIM sampler of N steps (e.g. t1s10) on t1's models: table1 with
#            T1SARGS (default T1ARGS; e.g. "--methods duskill" in a call whose T1ARGS name
#            other methods) and --sample-steps N into /tmp/t1s<N>, after copying /tmp/t1/models
#            there (t1 ran first, in this call or an earlier one on the warm machine); the
#            cells load those models, so the pair differs in the sampler alone. Its
#            cells and table come back in $R/t1s<N>
#   ps       benchmarks/pretrain_setup.py on /tmp/suite (PSARGS, e.g. "--method spirl-c"; default
#            DuSkill's 12 cells x 3 seeds): what a Table-1 pass spends before its first
#            pretraining chunk, part by part, into $R/ps
#   sp       benchmarks/sequence_position.py on /tmp/t1's models (t1 ran first; SPARGS, e.g.
#            "--level level3"; default speed source), into $R/sp
#   t2       Table 2 (T2ARGS), reusing /tmp/t1's speed models where they exist, else
#            pretraining
#   t2v<tag> a variant of t2 on t2's models (e.g. t2va with T2ARGSa="--methods duskill
#            --warmup-steps 3000"): table2 with T2ARGS<tag> into /tmp/t2v<tag>, after copying
#            /tmp/t2/pretrain there (t2 ran first, in this call or an earlier one on the warm
#            machine), so that the variants' online runs start from the same pretrained
#            models; its tables and records come back in $R/t2v<tag>
#   curve    the few-shot sample-efficiency curve (speed Level 3, 1 to 20 trajectories) into
#            /tmp/t1, sharing its cells and models; first generates /tmp/shots (20 few-shot
#            trajectories per speed Level-3 target) if missing. CURVEARGS, e.g.
#            "--curve-methods duskill spirl-c": each method's points are cached in
#            /tmp/t1/curves, so a later call on the warm machine adds a method
#   sw       a SAC sweep, `duskill-mjx online` with SWARGS (e.g. "--method duskill --level
#            level3 --seeds 2 --sweep actor_start=0,5000 --sweep alpha_lr=0.0003,0"), into
#            /tmp/sw (resumed on a warm machine); its sweep.md and result.json come back.
#            sw<tag> (e.g. sw1, sw2): the same with SWARGS<tag>, into /tmp/sw<tag>
#   cc       benchmarks/critic_check.py on the finished sw run (SWARGS, so the same run); cc<tag>
#            on sw<tag>'s: each run's critics against its replay's realized returns, into
#            $R/cc<tag>
# A table step, em or ps on a fresh machine (no /tmp/suite) first generates the suite that ds
# keeps (`duskill-mjx datasets --seed 1 --schedule queue`: its second run alone, without
# ds's timing run, and through the compilation cache below), logged as step `suite`.
# T1MODELS: pretrained models to bring back from /tmp/t1/models (e.g. "duskill/energy_source",
# about 6 MB per DuSkill cell), for diagnosing a cell on another machine.
# LIMIT: seconds for the whole script (keep it below the call's limit).
set -u
# T1ARGS names methods such as fist* and spirl*: split it into words without globbing, so
# a file in the folder whose name matches cannot replace a method's name.
set -f; T1A=(${T1ARGS:-}); T1S=(${T1SARGS:-${T1ARGS:-}}); set +f
T0=$(date +%s); LIMIT=${LIMIT:-570}
CB="--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL"  # the *_cb steps: loops in CUDA graphs
left() { echo $(( LIMIT - ($(date +%s) - T0) )); }
R=/tmp/gpu_session/r; rm -rf $R; mkdir -p $R  # outside $OUT: only the tarballs go back
# JAX's persistent compilation cache of the CLI steps (suite, t1*, t2*, curve, shots, sw*):
# /tmp/jaxcache, so a later call on the warm machine loads what an earlier one compiled.
# Each run also brings it back as $OUT/jaxcache_<card>.tgz (where under 15 MiB); kept here
# as the git-ignored .jaxcache/<card>.tgz and carried (carry ".jaxcache/h100.tgz": one
# card's, since .whl with both is over the 64-MiB carry limit), it seeds a fresh machine
# of that card. A stale cache only misses: JAX's key holds the jax version, the
# card and the program. The benchmark steps do not read it: they time cold compiles.
CARD=$(nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null | head -1 | awk '{print tolower($2)}')
CARD=${CARD:-none}; export DUSKILL_MJX_CACHE=/tmp/jaxcache
if [ ! -d /tmp/jaxcache ] && [ -f .jaxcache/$CARD.tgz ]; then
  tar xzf .jaxcache/$CARD.tgz -C /tmp && echo "# compilation cache seeded from .jaxcache/$CARD.tgz: \
$(ls /tmp/jaxcache | wc -l) entries" >> $R/steps.txt; fi
# A second run in the same call (another T1ARGS) keeps the first's tarball as results.1.tgz
# (then results.2.tgz, ...) instead of overwriting it.
if [ -e $OUT/results.tgz ]; then n=1; while [ -e $OUT/results.$n.tgz ]; do n=$((n + 1)); done
  mv $OUT/results.tgz $OUT/results.$n.tgz; fi
(nvidia-smi --query-gpu=name,memory.total --format=csv,noheader; git log --oneline -1; python -c "import jax; print(jax.__version__, jax.devices())") > $R/card.txt 2>&1
collect() {  # the table runs' outputs into $R, then $R into partial.tgz
  mkdir -p $R/t1 $R/t2 && cp -r /tmp/t1/cells /tmp/t1/embeddings /tmp/t1/table1.* $R/t1/ 2>/dev/null
  cp -r /tmp/t1/curves /tmp/t1/fewshot_curve.* $R/t1/ 2>/dev/null
  for t in /tmp/t1s*; do [ -d $t ] || continue; mkdir -p $R/${t#/tmp/}
    cp -r $t/cells $t/table1.* $R/${t#/tmp/}/ 2>/dev/null; done
  for t in /tmp/t2 /tmp/t2v*; do [ -d $t ] || continue; mkdir -p $R/${t#/tmp/}
    cp $t/table2.* $t/curves.* $t/sweep_*.md $R/${t#/tmp/}/ 2>/dev/null; done
  mkdir -p $R/sw  # each method's online record, also before the table exists
  for f in /tmp/t2/online/*/result.json /tmp/t2v*/online/*/result.json \
      /tmp/sw*/online/*/sweep.md /tmp/sw*/online/*/result.json; do
    [ -e $f ] || continue; g=${f#/tmp/}; g=${g%%/*}  # t2, t2va, sw, sw1, ...
    d=$R/sw; case $g in t2*) d=$R/$g ;; esac
    cp $f $d/${g}_$(basename $(dirname $f))_$(basename $f); done
  for m in ${T1MODELS:-}; do [ -e /tmp/t1/models/$m ] && mkdir -p $R/t1/models/$(dirname $m) \
    && cp -r /tmp/t1/models/$m $R/t1/models/$m; done
  (cd $R/.. && tar czf $OUT/partial.tgz r); }
step() { local name=$1; shift; local t=$(left); if [ $t -le 20 ]; then echo "skip $name" >> $R/steps.txt; return; fi
  local s=$(date +%s); timeout $((t - 15)) "$@" > $R/log_$name.txt 2>&1; echo "$name rc=$? $(( $(date +%s) - s ))s" >> $R/steps.txt
  collect; }  # what is done survives a call cut short
datasets() {  # step NAME: `duskill-mjx datasets` into DIR unless DIR holds a finished one
  # (a manifest); a folder without one is a cut-off generation's, replaced
  local name=$1 dir=$2; shift 2; [ -f $dir/manifest.json ] && return; rm -rf $dir
  step $name python -m train.cli datasets --out $dir "$@"; }
t1_models() {  # table2's --models where /tmp/t1 kept Table 1's speed models, else nothing
  [ -d /tmp/t1/models/duskill/speed_source ] && echo "--models /tmp/t1"; }
for s in ${STEPS}; do
  # <step>_cb / <step>_at0: the same step with the CB flags / autotuning off, into $R/cb / $R/at0.
  b=$s; O=$R; X=${XLA_FLAGS:-}
  case $s in *_cb) b=${s%_cb}; O=$R/cb; X="$X $CB" ;; *_at0) b=${s%_at0}; O=$R/at0; X="$X --xla_gpu_autotune_level=0" ;; esac
  # the suite the ds step keeps (seed 1, queue), alone and through the compilation cache
  case $b in t1*|t2*|em|sw*|sp|ps|curve) datasets suite /tmp/suite --seed 1 --schedule queue ;; esac
  mkdir -p $O; K=""; [ $O = $R ] && K="--keep /tmp/suite"  # only the plain ds step keeps its suite
  run() { step $s env XLA_FLAGS="$X" "$@"; }
  case $b in
    gt) run python -m pytest -v -rA -m gpu tests -p no:cacheprovider ;;
    env) run python benchmarks/env_throughput.py --steps 100 --repeats 2 --out $O ${ENVARGS:---batch 4096 16384 65536} ;;
    acc) run python benchmarks/expert_acceptance.py --episodes 100 --out $O ${ACCARGS:-} ;;
    cfg) run python benchmarks/config_check.py --episodes 20 --out $O ${CFGARGS:-} ;;
    mat) run python benchmarks/domain_matrix.py --episodes 100 --out $O ${MATARGS:-} ;;
    ds) run python benchmarks/datasets.py --out $O $K --overwrite ${DSARGS:-} ;;  # asked for: may replace /tmp/suite
    pre) run python benchmarks/pretrain.py --seeds 1 8 --chunk 1000 --chunks 3 --out $O ${PREARGS:-} ;;
    sac) run python benchmarks/sac.py --out $O ${SACARGS:-} ;;
    sacw) rm -rf /tmp/sac_cache
      for w in cold warm; do step sacw_$w env XLA_FLAGS="$X" python benchmarks/sac.py \
        --out $O/$w --cache /tmp/sac_cache ${SACARGS:-}; done ;;
    sacab) for a in 0 1; do step sacab_$a env XLA_FLAGS="$X" python benchmarks/sac.py \
        --out $O/ahead$a --ahead $a ${SACARGS:-}; done ;;
    sc) run python benchmarks/sac_compile.py --num-envs 50 --eval-envs 10 ${SCARGS:-} ;;
    jit) run python benchmarks/jitter_tolerance.py --episodes 20 --out $O ${JITARGS:-} ;;
    em) run python benchmarks/energy_measure.py --data /tmp/suite --out $O ${EMARGS:-} ;;
    t1) run python -m train.cli table1 --data /tmp/suite --out /tmp/t1 "${T1A[@]}" ;;
    t1_*) d=${b#t1_}; run python -m train.cli table1 --data /tmp/suite --out /tmp/t1 --domains $d "${T1A[@]}" ;;
    t1s*) n=${b#t1s}
        if [ ! -d /tmp/t1/models ]; then
          echo "skip $s: no /tmp/t1/models to start from (run t1 first)" >> $R/steps.txt; continue; fi
        mkdir -p /tmp/$b; [ -d /tmp/$b/models ] || cp -r /tmp/t1/models /tmp/$b/
        run python -m train.cli table1 --data /tmp/suite --out /tmp/$b "${T1S[@]}" --sample-steps $n ;;
    ps) run python benchmarks/pretrain_setup.py --data /tmp/suite --out $O/ps --overwrite ${PSARGS:-} ;;
    sp) run python benchmarks/sequence_position.py --table /tmp/t1 --data /tmp/suite \
          --out $O/sp --overwrite ${SPARGS:-} ;;
    t2) m=$(t1_models)  # else t2 pretrains
        run python -m train.cli table2 --data /tmp/suite $m --out /tmp/t2 ${T2ARGS:-} ;;
    t2v*) v=T2ARGS${b#t2v}; m=$(t1_models)
        if [ -z "$m" ] && [ ! -d /tmp/t2/pretrain ]; then
          echo "skip $s: no /tmp/t2/pretrain to start from (run t2 first)" >> $R/steps.txt; continue; fi
        mkdir -p /tmp/$b; [ -z "$m" ] && [ ! -d /tmp/$b/pretrain ] && cp -r /tmp/t2/pretrain /tmp/$b/
        run python -m train.cli table2 --data /tmp/suite $m --out /tmp/$b ${!v:-} ;;
    curve) datasets shots /tmp/shots --domains speed --levels level3 --splits fewshot \
          --fewshot-per-config 20 --spare-per-config 2
        run python -m train.cli reproduce --data /tmp/suite --shots-data /tmp/shots \
          --out /tmp/t1 --parts curve ${CURVEARGS:-} ;;
    sw*) v=SWARGS${b#sw}; run python -m train.cli online --data /tmp/suite --out /tmp/$b ${!v:-} ;;
    cc*) t=${b#cc}; v=SWARGS$t
        if [ ! -f /tmp/sw$t/online/*/result.json ]; then
          echo "skip $s: no finished /tmp/sw$t run (run sw$t first)" >> $R/steps.txt; continue; fi
        run python benchmarks/critic_check.py --data /tmp/suite --out /tmp/sw$t ${!v:-} \
          --check-out $O/cc$t --overwrite ;;
    *) echo "unknown step $s" >> $R/steps.txt ;;
  esac
done
collect
if [ -d /tmp/jaxcache ]; then  # the compilation cache, for a later fresh machine of this card
  tar czf /tmp/jaxcache_$CARD.tgz -C /tmp jaxcache; z=$(stat -c %s /tmp/jaxcache_$CARD.tgz)
  if [ $z -le 15728640 ]; then mv /tmp/jaxcache_$CARD.tgz $OUT/
  else echo "# compilation cache: $z bytes compressed, over 15 MiB, not brought back" >> $R/steps.txt; fi; fi
# Only results.tgz (and the cache) comes back (the tool returns at most 8 files).
cd $R/.. && tar czf $OUT/results.tgz r && rm -f $OUT/partial.tgz && cat r/steps.txt && tail -n 4 r/log_*.txt | cut -c1-400
