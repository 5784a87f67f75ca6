"""Hydra callback that gathers a multirun into one comparison table and one report.

``on_job_end`` runs where the job ran (the worker, for the submitit and joblib launchers):
it writes ``job_result.json`` (overrides, status, headline numbers, verdicts) into the job's
folder. ``on_multirun_end`` runs in the launching process: it reads every job's file and
writes ``comparison.csv``, ``comparison.md`` and a combined ``report.html`` / ``report.md`` /
``summary.json`` into the sweep folder (``quavjax.app.gather``).
"""

from __future__ import annotations

import json
import logging
import os
from typing import Any

from hydra.experimental.callback import Callback

log = logging.getLogger("quavjax")

RESULT_FILE = "job_result.json"


class GatherCallback(Callback):
    def __init__(self, enabled: bool = True) -> None:
        self.enabled = enabled
        self.sweep_dir = None

    def on_multirun_start(self, config, **kwargs: Any) -> None:
        self.sweep_dir = str(config.hydra.sweep.dir)

    def on_job_end(self, config, job_return, **kwargs: Any) -> None:
        if not self.enabled:
            return
        from hydra.core.hydra_config import HydraConfig
        from hydra.core.utils import JobStatus

        from quavjax.report.document import jsonable

        try:
            hc = HydraConfig.get()
        except ValueError:
            return
        outdir = hc.runtime.output_dir
        rec = {
            "num": hc.job.get("num", None),
            "overrides": list(hc.overrides.task),
            "choices": {k: v for k, v in dict(hc.runtime.choices).items() if not k.startswith("hydra/")},
            "output_dir": outdir,
            "status": job_return.status.name if job_return.status is not None else "UNKNOWN",
        }
        if job_return.status == JobStatus.COMPLETED:
            rec["result"] = job_return.return_value
        else:
            rec["error"] = f"{type(job_return._return_value).__name__}: {job_return._return_value}"
        os.makedirs(outdir, exist_ok=True)
        tmp = os.path.join(outdir, RESULT_FILE + ".tmp")
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(jsonable(rec), fh, indent=2, allow_nan=False)
        os.replace(tmp, os.path.join(outdir, RESULT_FILE))

    def on_multirun_end(self, config, **kwargs: Any) -> None:
        if not self.enabled:
            return
        from .gather import gather

        sweep_dir = self.sweep_dir or str(config.hydra.sweep.dir)
        try:
            paths = gather(sweep_dir)
        except Exception as e:  # the jobs' own reports stay valid; say why the combined one is missing
            log.error("quavjax: could not build the combined sweep report in %s: %s", sweep_dir, e)
            raise
        print(f"quavjax: sweep report written to {paths.get('html', sweep_dir)}", flush=True)
