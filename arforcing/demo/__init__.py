"""`arforcing demo`: AR Forcing vs continued parallel training on the embedded world, end to end.

    from arforcing.demo import get_profile, run_demo
    summary = run_demo("runs/demo", get_profile("quick"))

See pipeline.py (stages and the run directory), profiles.py (sizes and budgets; profile_files.py reads
them), summary.py
(the statistics in summary.json).
"""

import importlib

# Exported name -> submodule, imported on first use (PEP 562 module __getattr__): `arforcing --help`
# reads only the profiles and must not import the pipeline (torch, torchvision).
_EXPORTS = {"PROFILES": "profile_files", "Demo": "pipeline", "DemoProfile": "profiles", "format_summary": "table",
            "get_profile": "profile_files", "run_demo": "pipeline"}

__all__ = ["PROFILES", "Demo", "DemoProfile", "format_summary", "get_profile", "run_demo"]


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"arforcing.demo.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
