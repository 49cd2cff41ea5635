"""Running a campaign: the cases a table lacks, on Dask (local worker processes or a
scheduler) or in this process, streamed into the table, then the summary and the report."""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from firmware_sim.platform.config import PlatformConfig
from host.jsonio import write_atomically, write_json
from workbench.campaigns.model import (
    FORMAT_VERSION,
    SHARED,
    CampaignError,
    CampaignSpec,
    Case,
    Plant,
)
from workbench.campaigns.table import CaseTable, case_row
from workbench.campaigns.worker import prepare_image, run_case


def default_workers() -> int:
    """One worker process per core this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (
        os.cpu_count() or 1)


def local_workers(workers: int | None) -> str:
    """How many local workers run, in words."""
    count = workers or default_workers()
    return f"{count} local worker process{'es' if count != 1 else ''}"


def dask_available() -> bool:
    try:
        import distributed  # noqa: F401
    except ImportError:
        return False
    return True


@contextmanager
def dask_client(workers: int | None = None, scheduler: str | None = None) -> Iterator[Any]:
    """A Dask client: of ``scheduler`` (an existing cluster, e.g. tcp://127.0.0.1:8786), or
    of a LocalCluster with ``workers`` single-threaded processes (default one per core),
    listening on 127.0.0.1 only and without a dashboard."""
    if not dask_available():
        raise CampaignError("fcpid campaign runs on Dask: pip install -e '.[campaign]' "
                            "(dask.distributed)")
    import logging

    from distributed import Client, LocalCluster

    if scheduler is not None:
        client = Client(scheduler, timeout="20s")
        try:
            yield client
        finally:
            client.close()
        return
    cluster = LocalCluster(n_workers=workers or default_workers(), threads_per_worker=1,
                           processes=True, host="127.0.0.1", dashboard_address=None,
                           silence_logs=logging.ERROR)
    client = Client(cluster)
    try:
        yield client
    finally:
        client.close()
        cluster.close()


Progress = Callable[[int, int, int], None]
"""(cases done, of them failed, total cases)."""


@dataclass
class Outcome:
    """What :func:`run_campaign` did: the finished table's rows and the counts."""

    rows: dict[int, dict[str, str]]
    ran: int
    reused: int
    prepared: dict[str, dict[str, Any]]
    elapsed_s: float


def _image_key(spec: CampaignSpec, plant: Plant) -> str:
    return "shared" if spec.image.mode == SHARED else f"plant-{plant.index}"


def _image_platform(spec: CampaignSpec, plant: Plant) -> PlatformConfig | None:
    return spec.nominal if spec.image.mode == SHARED else plant.config


def open_output(spec: CampaignSpec, out_dir: Path) -> CaseTable:
    """The output directory's table, after checking the directory holds this campaign's
    results or none (``spec.json`` records its fingerprint)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    marker = out_dir / "spec.json"
    fingerprint = spec.fingerprint()
    if marker.exists():
        try:
            recorded = json.loads(marker.read_text(encoding="utf-8")).get("fingerprint")
        except (OSError, ValueError):
            recorded = None
        if recorded != fingerprint:
            raise CampaignError(f"{out_dir} holds the results of another campaign spec (or "
                                "another version of this one): use another --out, or remove it")
    else:
        write_atomically(marker, json.dumps({"fingerprint": fingerprint, "spec": spec.origin,
                                             "format": FORMAT_VERSION}, indent=2) + "\n")
    return CaseTable(out_dir / "cases.csv", spec.header)


def _load_prepared(directory: Path, key: str) -> dict[str, Any] | None:
    image, info = directory / f"{key}.fcpimg", directory / f"{key}.json"
    if image.exists() and info.exists():
        return {"image": image.read_bytes(), "info": json.loads(info.read_text("utf-8"))}
    return None


def _save_prepared(directory: Path, key: str, prepared: Mapping[str, Any]) -> None:
    write_atomically(directory / f"{key}.fcpimg", prepared["image"])
    write_json(str(directory / f"{key}.json"), dict(prepared["info"]))


def run_campaign(spec: CampaignSpec, out_dir: Path,
                 connect: Callable[[], AbstractContextManager[Any]],
                 progress: Progress | None = None, retry_failed: bool = False) -> Outcome:
    """Run every case of ``spec`` not yet in ``out_dir``'s table on the Dask client that
    ``connect()`` opens (only if a case is missing; e.g. ``lambda: dask_client(2)``),
    recording each as it finishes; returns the complete table (rewritten in case order)."""
    start = time.monotonic()
    table = open_output(spec, out_dir)
    rows = table.load()
    if retry_failed:
        rows = {i: r for i, r in rows.items() if not r["error"]}
    pending = [c for c in spec.cases if c.index not in rows]
    reused = len(spec.cases) - len(pending)
    failed = sum(1 for r in rows.values() if r["error"])
    say = progress or (lambda done, failed, total: None)
    say(reused, failed, len(spec.cases))
    images_dir = out_dir / "images"
    prepared: dict[str, dict[str, Any]] = {}
    for plant in spec.plants:
        key = _image_key(spec, plant)
        if key not in prepared and (found := _load_prepared(images_dir, key)) is not None:
            prepared[key] = found
    for case in pending:
        plant = spec.plants[case.plant]
        if plant.config is None:  # not a valid platform: recorded without a worker
            rows[case.index] = case_row(spec, case, {"error": plant.error})
            table.append(rows[case.index])
            failed += 1
    pending = [c for c in pending if spec.plants[c.plant].config is not None]
    say(len(rows), failed, len(spec.cases))
    if pending:
        with connect() as client:
            failed = _run_on(client, spec, pending, table, rows, prepared, images_dir,
                             failed, say)
    table.rewrite(rows)
    return Outcome(rows, len(spec.cases) - reused, reused,
                   {k: v["info"] for k, v in prepared.items()},
                   time.monotonic() - start)


def _run_on(client: Any, spec: CampaignSpec, pending: list[Case], table: CaseTable,
            rows: dict[int, dict[str, str]], prepared: dict[str, dict[str, Any]],
            images_dir: Path, failed: int, say: Progress) -> int:
    """Submit the images still to make and the pending cases; record each case as it
    finishes (``rows``, ``table``). Returns the count of failed cases."""
    from distributed import as_completed

    futures: dict[Any, tuple[str, Any]] = {}
    images: dict[str, Any] = {}
    for case in pending:
        plant = spec.plants[case.plant]
        key = _image_key(spec, plant)
        if key not in images:
            if key in prepared:
                [images[key]] = client.scatter([prepared[key]], hash=False)
            else:
                images[key] = client.submit(prepare_image, spec.image,
                                            _image_platform(spec, plant), pure=False,
                                            key=f"prepare-{key}-{_nonce()}")
                futures[images[key]] = ("image", key)
        future = client.submit(run_case, case, plant.config, images[key], spec.experiments,
                               spec.plan, pure=False, key=f"case-{case.index}-{_nonce()}")
        futures[future] = ("case", case)
    for future in as_completed(list(futures)):
        kind, what = futures.pop(future)
        try:
            result = future.result()
        except Exception as exc:  # the worker died or the cluster went away: recorded
            result = {"error": f"{type(exc).__name__}: {exc}"}
        if kind == "image":
            if "image" in result:
                _save_prepared(images_dir, what, result)
                prepared[what] = result
            continue
        rows[what.index] = case_row(spec, what, result)
        table.append(rows[what.index])
        failed += bool(rows[what.index]["error"])
        say(len(rows), failed, len(spec.cases))
    return failed


def _nonce() -> str:
    """Unique task keys per invocation: a cluster that saw an earlier run of the same case
    (a rerun after a kill) must run it again, not hand back a stale or lost result."""
    return os.urandom(6).hex()


def summarize(spec: CampaignSpec, outcome: Outcome, where: str) -> dict[str, Any]:
    """The campaign's JSON document: what ran, where, and the robustness statistics."""
    from workbench.campaigns.report import statistics

    rows = [outcome.rows[i] for i in sorted(outcome.rows)]
    image = (f"{spec.image.mode}: " + (spec.image.params_origin if spec.image.image_bytes else
             f"{Path(spec.image.params_origin).name}"
             + (", tuned" if spec.image.tune else "")
             + (", friction identified" if spec.image.identify else ", friction as given")))
    return {
        "name": spec.name, "spec": spec.origin, "fingerprint": spec.fingerprint(),
        "controllers": list(spec.controllers), "experiments": list(spec.experiments),
        "seeds": len(spec.seeds), "plants": len(spec.plants),
        "parameters": list(spec.parameter_names), "image": image,
        "cases": len(rows), "failed": sum(1 for r in rows if r["error"]),
        "ran": outcome.ran, "reused": outcome.reused, "workers": where,
        "sim_time_s": sum(float(r["sim_time_s"]) for r in rows if r["sim_time_s"]),
        "elapsed_s": outcome.elapsed_s, "images": outcome.prepared,
        "statistics": statistics(rows, spec.controllers, spec.experiments),
    }


def write_results(spec: CampaignSpec, outcome: Outcome, out_dir: Path, where: str
                  ) -> dict[str, Any]:
    """campaign.json, report.md, report.html and the plots; returns the JSON document."""
    from workbench.campaigns.report import write_report

    summary = summarize(spec, outcome, where)
    rows = [outcome.rows[i] for i in sorted(outcome.rows)]
    write_report(summary, rows, spec.parameter_names, out_dir)
    write_json(str(out_dir / "campaign.json"), summary)
    return summary
