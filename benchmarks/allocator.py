"""The allocator option shared by the benchmarks: like the recipes, each benchmark first calls
:func:`pddm_torchrl.memory.retain_freed_memory`; ``--system-malloc`` keeps glibc's defaults
(the A/B of that setting)."""

from __future__ import annotations

import argparse

from pddm_torchrl.memory import retain_freed_memory


def add_system_malloc_flag(parser: argparse.ArgumentParser) -> None:
    """Add ``--system-malloc`` to ``parser``."""
    parser.add_argument(
        "--system-malloc",
        action="store_true",
        help="keep glibc's default thresholds (skip retain_freed_memory, as the recipes do "
        "with retain_freed_memory=false)",
    )


def apply_allocator(args: argparse.Namespace) -> str:
    """Call ``retain_freed_memory()`` unless ``--system-malloc``; return the setting's name."""
    if args.system_malloc:
        return "glibc default malloc"
    retain_freed_memory()
    return "retain_freed_memory"
