"""``tests/shards/conftest.py``'s plain shard-writing helpers for tests outside ``tests/shards/`` (a conftest
is not importable by name): ``load_shardgen()`` loads it once per process."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

_NAME = "priorkit_tests_shardgen"


def load_shardgen() -> ModuleType:
    if _NAME not in sys.modules:
        spec = importlib.util.spec_from_file_location(_NAME, Path(__file__).parent / "shards" / "conftest.py")
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules[_NAME] = module
        spec.loader.exec_module(module)
    return sys.modules[_NAME]
