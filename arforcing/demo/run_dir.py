"""A demo run directory's pin (DIR/demo.json): the profile fields that decide its stages' results.

Resuming with another profile would mix incompatible results, so it is refused, naming the fields that
differ; fields that change no finished stage are not pinned, and arms added after the pinned ones extend
the run (their stages are new).
"""

from __future__ import annotations

from pathlib import Path

from arforcing.demo.profiles import DemoProfile, pinned_dict, section_digest
from arforcing.utils.io import atomic_write_json
from arforcing.utils.resume import differing_fields, read_pin

RUN_FORMAT = "arforcing.demo.run/1"

# profile fields that change no finished stage: left out of the pin, so a run dir resumes (or is extended)
# with other values of them: more seeds extend a run; contrasts change only the summary (an input of its
# stage); a sampler variant adds evaluations; the file's name, description and budgets change nothing
UNPINNED = ("name", "seeds", "budget_s", "description", "contrasts", "sampler_variants")


def check_run_dir(out: Path, p: DemoProfile) -> None:
    """DIR/demo.json pins the profile: resuming with another one would mix incompatible results. Arms added
    after the pinned ones extend the run (their stages are new), and the pin then holds them."""
    path = out / "demo.json"
    pinned = {k: v for k, v in pinned_dict(p).items() if k not in UNPINNED}
    wanted = {"format": RUN_FORMAT, "profile": pinned, "digest": section_digest(pinned)}
    old = read_pin(path)
    if old is None:
        atomic_write_json(path, wanted)
        return
    if old.get("format") != RUN_FORMAT or not isinstance(old.get("profile"), dict):
        raise ValueError(f"{path}: format {old.get('format')!r}, expected {RUN_FORMAT!r}: made by another version; "
                         f"use another --out or delete {out}")
    old_profile = {k: v for k, v in old["profile"].items() if k not in UNPINNED}
    if old_profile == pinned:
        return
    if _adds_arms(old_profile, pinned):
        atomic_write_json(path, wanted)
        return
    diff = differing_fields(old_profile, pinned)
    raise ValueError(f"{out} was made with a different demo profile (differs in: {', '.join(diff)}); "
                     f"use another --out or delete {out}")


def _adds_arms(old: dict, pinned: dict) -> bool:
    """Whether `pinned` is the `old` pinned profile with arms added after its own, each of those unchanged
    and every other field the same."""
    old_arms, arms = old.get("arms", []), pinned.get("arms", [])
    rest = {k: v for k, v in old.items() if k != "arms"} == {k: v for k, v in pinned.items() if k != "arms"}
    return rest and len(arms) > len(old_arms) and arms[: len(old_arms)] == old_arms
