"""Settings of the compiled programs that several test files share.

An MJX program costs 30-60 s to compile on a CPU, and a program is compiled again for
every new lane count. So the 150-step expert collector is one jitted function
(conftest.py's ``expert_collect``), always called with ``LANES`` lanes: by
tests/test_experts.py (generate_suite's rounds included: they are 6 lanes wide), by the
1-device side of tests/test_sharding.py, and, as a 4-device program of the same config,
by tests/sharding_worker.py.
"""

from experts.generate import CollectorConfig

COLLECTOR = CollectorConfig(max_steps=150, chunk=50)
LANES = 6
