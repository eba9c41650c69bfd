"""A stage command's process: its heavy libraries set aside from the cyclic garbage collector
(one way for every stage)."""
from __future__ import annotations

import gc
import importlib
from contextlib import contextmanager


@contextmanager
def set_aside_from_gc():
    """Context: the objects alive on entry set aside from Python's cyclic garbage collector
    (``gc.freeze``) for the block, so the full collections inside it only walk what the block
    makes; on exit they are handed back (``gc.unfreeze``) unless the caller had frozen objects
    itself (a freeze is its owner's to undo)."""
    frozen_before = gc.get_freeze_count() > 0
    gc.freeze()
    try:
        yield
    finally:
        if not frozen_before:
            gc.unfreeze()


@contextmanager
def long_lived_imports(*modules: str):
    """Context: ``modules`` imported one by one, each set aside from Python's cyclic garbage
    collector once loaded (``set_aside_from_gc``), for the stage run inside the block. Their
    modules, classes and functions live as long as the process, and every full collection that
    the imports and the stage's work trigger would otherwise walk all of them again (measured on
    a demo scan: 0.27 / 0.30 / 0.32 s CPU of collections in the wrap / texture / demo-data
    commands, 0.40-0.46 s in the landmark command; about 300 collections each). The objects the
    stage makes are collected as before; results are unchanged. On exit the freeze is undone (a
    caller running several stages in one process, a test, collects as before); the command's own
    process skips the interpreter's final walk (``pipeline.cli.main``)."""
    with set_aside_from_gc():   # what is loaded already: the CLI and its imports
        for name in modules:
            importlib.import_module(name)
            gc.freeze()
        yield
