"""`arforcing demo`: AR Forcing vs continued parallel training on the embedded world, end to end.

    from arforcing.demo import get_profile, run_demo
    summary = run_demo("runs/demo", get_profile("quick"))

See pipeline.py (stages and the run directory), profiles.py (sizes and budgets), summary.py
(the statistics in summary.json).
"""

from arforcing.demo.pipeline import Demo, run_demo
from arforcing.demo.profiles import PROFILES, DemoProfile, get_profile
from arforcing.demo.table import format_summary

__all__ = ["PROFILES", "Demo", "DemoProfile", "format_summary", "get_profile", "run_demo"]
