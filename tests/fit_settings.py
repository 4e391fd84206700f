"""The tests' way to build a fit's settings from flat keyword names (the flags' names)."""

from dataclasses import fields

from polgs.config import FitConfig, RunSettings, replace

RUN_FIELDS = {f.name for f in fields(RunSettings)}


def settings(**kw) -> tuple[FitConfig, RunSettings]:
    """(FitConfig, RunSettings) from flat names: RunSettings' fields go to the run settings, the others to
    the config (polgs.config.replace): `Trainer(ds, out, *settings(iterations=3, threads=1))`."""
    run = RunSettings(**{k: v for k, v in kw.items() if k in RUN_FIELDS})
    return replace(FitConfig(), **{k: v for k, v in kw.items() if k not in RUN_FIELDS}), run
