"""Running a campaign: its runs not yet finished, on local worker processes or a Dask cluster; then
DIR/results.csv and DIR/report.md.

A run whose summary.json says ok is not run again; a failed one only with ``retry_failed``. Realtime runs go
after the others, one at a time (a realtime run keeps the clock only with the cores to itself).

Executors: ``local`` (``jobs`` worker processes; ``jobs = 1`` runs in this process) or ``dask://HOST:PORT``,
an existing Dask distributed scheduler whose workers run the same function; DIR must be on a file system the
workers share, and the workers need this package installed (``pip install 'dh-hil-bench[dask]'``).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import re
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Callable

from hil.campaign.report import report_markdown
from hil.campaign.results import COLUMNS, fault_text, row_of, write_csv
from hil.campaign.runner import finished, run_one
from hil.campaign.spec import Campaign, CampaignError, RunPlan
from hil.progress import Progress


def task(c: Campaign, plan: RunPlan, out: Path) -> dict:
    """What a worker needs of one run (picklable): its plan, the resolved scenario, its directory."""
    return {"id": plan.id, "name": plan.name, "campaign": c.name, "runner": c.runner, "sets": list(plan.sets),
            "faults": [dict(f) for f in plan.faults], "repeat": plan.repeat, "group": plan.group,
            "scenario_toml": plan.scenario_toml, "out": str(out / "runs" / plan.id),
            "realtime": plan.realtime}


def _clock(s: float) -> str:
    s = int(round(s))
    return f"{s // 60}:{s % 60:02d}"


def _failed_row(task: dict, why: str) -> dict:
    return {**{k: None for k in COLUMNS}, "id": task["id"], "name": task["name"], "status": "failed",
            "failure": why, "runner": task["runner"], "overrides": " ".join(task["sets"]),
            "faults": " ".join(fault_text(f) for f in task["faults"]), "repeat": task["repeat"],
            "group": task["group"]}


def _run_local(tasks: list[dict], jobs: int, done: Callable[[dict], None]) -> None:
    if jobs == 1:
        for t in tasks:
            done(run_one(t))
        return

    with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn")) as pool:
        futures = {pool.submit(run_one, t): t for t in tasks}
        try:
            for fut in as_completed(futures):
                try:
                    done(fut.result())
                except Exception as e:          # noqa: BLE001 - a lost worker fails its run only
                    done(_failed_row(futures[fut], f"worker lost: {type(e).__name__}: {e}"))
        except KeyboardInterrupt:
            for fut in futures:
                fut.cancel()
            raise


def _run_dask(tasks: list[dict], address: str, done: Callable[[dict], None]) -> None:
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise CampaignError("--executor dask:// needs Dask distributed: pip install 'dh-hil-bench[dask]'") from None
    try:
        client = Client(address, timeout=30)
    except (OSError, TimeoutError) as e:
        raise CampaignError(f"--executor: no Dask scheduler at {address}: {e}") from None
    with client:
        futures = {client.submit(run_one, t, pure=False): t for t in tasks}
        try:
            for fut in as_completed(list(futures)):
                try:
                    done(fut.result())
                except Exception as e:          # noqa: BLE001 - a lost worker fails its run only
                    done(_failed_row(futures[fut], f"dask: {type(e).__name__}: {e}"))
        except KeyboardInterrupt:
            client.cancel(list(futures))
            raise


def _address(executor: str) -> str | None:
    """None for local, the scheduler's tcp:// address for dask://HOST:PORT."""
    if executor == "local":
        return None
    m = re.fullmatch(r"dask://([^:/\s]+):(\d+)/?", executor)
    if not m:
        raise CampaignError(f"--executor: expected local or dask://HOST:PORT, got {executor!r}")
    return f"tcp://{m[1]}:{m[2]}"


def run(c: Campaign, out: Path, jobs: int = 1, executor: str = "local", retry_failed: bool = False,
        stream=sys.stderr, quiet: bool = False) -> list[dict]:
    """Run the campaign's runs not yet finished into ``out``; write results.csv and report.md; the rows."""
    address = _address(executor)
    if jobs < 1:
        raise CampaignError(f"-j: must be >= 1, got {jobs}")
    out = out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    (out / "campaign.toml").write_text(c.text)
    (out / "plan.json").write_text(json.dumps([{"id": p.id, "name": p.name, "sets": p.sets, "faults": p.faults,
                                                "repeat": p.repeat} for p in c.runs], indent=1))
    rows: dict[str, dict] = {}
    tasks = []
    for p in c.runs:
        t = task(c, p, out)
        s = finished(Path(t["out"]), p.id)
        if s is not None and (s.get("status") == "ok" or not retry_failed):
            rows[p.id] = row_of(s)
        else:
            tasks.append(t)
    display = Progress(stream, quiet, every=0)
    tally = {"ran": 0, "failed": 0}
    if not quiet:
        where = "this process" if address is None and jobs == 1 else (f"{jobs} local processes" if address is None
                                                                     else f"Dask scheduler {address}")
        print(f"hil campaign {c.name}: {len(c.runs)} runs, {len(rows)} already finished, {len(tasks)} to run on "
              f"{where}; out {out}", file=stream, flush=True)
    t0, start = time.perf_counter(), time.time()

    def done(row):
        rows[row["id"]] = row
        tally["ran"] += 1
        tally["failed"] += row["status"] != "ok"
        el = time.perf_counter() - t0
        eta = el / tally["ran"] * (len(tasks) - tally["ran"])
        text = (f"{len(rows)}/{len(c.runs)} runs, {tally['failed']} failed, {_clock(el)} elapsed, "
                f"ETA {_clock(eta)}")
        display.show(len(rows) / len(c.runs), text, line=f"{text}: {row['name']} {row['status']}")
    shared = [t for t in tasks if not t["realtime"]]
    alone = [t for t in tasks if t["realtime"]]
    try:
        if shared:
            (_run_local(shared, jobs, done) if address is None else _run_dask(shared, address, done))
        for t in alone:                 # a realtime run keeps the clock only with the cores to itself
            (_run_local([t], 1, done) if address is None else _run_dask([t], address, done))
    finally:
        display.finish()
        ordered = [rows[p.id] for p in c.runs if p.id in rows]
        write_csv(ordered, out / "results.csv")
        log = out / "invocations.jsonl"
        if tally["ran"]:
            with open(log, "a") as fh:
                fh.write(json.dumps({"start": time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(start)),
                                     **tally, "wall_s": time.perf_counter() - t0,
                                     "executor": f"-j {jobs}" if address is None else f"Dask {address}"}) + "\n")
        (out / "report.md").write_text(report_markdown(c, ordered, _invocations(log, ordered)))
    return ordered


def _invocations(log: Path, rows: list[dict]) -> str:
    """The report's line on how the runs were run: each invocation that ran some (DIR/invocations.jsonl)."""
    try:
        done = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    except (OSError, ValueError):
        done = []
    ran = "; ".join(f"{d['start']}: {d['ran']} runs in {d['wall_s']:.0f} s wall ({d['executor']})" for d in done)
    own = f"the runs' own wall times add up to {sum(r['wall_s'] or 0.0 for r in rows):.0f} s."
    return f"Invocations that ran runs: {ran}; {own}" if done else own[0].upper() + own[1:]
