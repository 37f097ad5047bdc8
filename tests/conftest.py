"""Session fixtures: one small synthetic world (fixtures_world.py) and its cache (fixtures_cache.py)."""

import os

# Keep torch from oversubscribing the 2 CI cores when tests run model code.
os.environ.setdefault("OMP_NUM_THREADS", "2")

from fixtures_cache import *  # noqa: E402,F401,F403
from fixtures_world import *  # noqa: E402,F401,F403
