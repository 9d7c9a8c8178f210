"""Infrastructure that every layer of the project uses, importing nothing of the rest of it.

* :mod:`duskill_base.files`: atomic writes, JSON, sha256 of a file.
* :mod:`duskill_base.lanes`: lanes and seeds over the local devices (``shard_map``,
  ``NamedSharding``), the per-lane select and the lane mapping.
* :mod:`duskill_base.xla`: ``jit`` with MJX's CPU compiler options, the background
  compile, the persistent compilation cache.
* :mod:`duskill_base.provenance`: the commit and the source digest recorded with results.
* :mod:`duskill_base.runlog`: a run's log as it goes, JSON lines and TensorBoard events.
"""
