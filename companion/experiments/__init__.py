"""The thesis' evaluation (chapter 4) reproduced in the built-in simulator.

One module per experiment; each exposes `NAME`, `TITLE`, `DEFAULT_TRIALS`, `plan(trials, out, data)`
(the flights to fly, as `TrialSpec`s) and `analyse(results, out)` (tables, CSV and plots as a
`Report`). `runner` flies the plans as a campaign (`campaign`: Dask distributed or the local process
pool, resumable); `results_doc` writes docs/results.md. Some experiments fly over the ground photographs
that `companion data fetch` brings into the user cache (`dataset`, `data`).
"""

from __future__ import annotations

#: experiment name -> module, in the order `all` runs them
EXPERIMENTS: dict[str, str] = {
    "sim-offsets": "companion.experiments.sim_offsets",
    "environments": "companion.experiments.environments",
    "lens": "companion.experiments.lens",
    "scene-change": "companion.experiments.scene_change",
    "failure-cases": "companion.experiments.failure_cases",
}

#: experiments run only by name (not part of `all` and docs/results.md)
EXTRA: dict[str, str] = {
    "safety": "companion.experiments.safety",
    "hardware-check": "companion.experiments.hardware_check",
    "field-sweeps": "companion.experiments.field_sweeps",
}
