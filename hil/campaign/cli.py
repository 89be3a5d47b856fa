"""``hil campaign CAMPAIGN``: a matrix of scenario runs, in parallel, resumable, with results and a report.

Exit status: 0 every run ran (and passed its checks), 1 a run failed, 2 a bad campaign or option, 4 a run
failed one of its scenario's checks, 130 interrupted.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from hil import verdict
from hil.campaign import executors, spec
from hil.campaign.results import fault_text


def arguments(ap) -> None:
    ap.description = ("Run a campaign: a matrix of scenario runs in parallel, resumable, each with its recording; "
                      "DIR/results.csv and DIR/report.md. Built-ins: the thesis's Table 7 (thesis-table7, "
                      "thesis-table7-two-act) and 6.1.9 simulation study (thesis-simulation), the fault sweep.")
    ap.add_argument("campaign", nargs="?", help="a built-in name (--list) or a campaign TOML file")
    ap.add_argument("--out", help="campaign directory (default runs/campaign-<name>); rerunning resumes it")
    ap.add_argument("-j", "--jobs", type=int, default=1, help="local worker processes (default 1)")
    ap.add_argument("--executor", default="local", help="local (default) or dask://HOST:PORT")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a scenario field in every run, after the campaign's own overrides")
    ap.add_argument("--params", action="append", default=[], metavar="FILE",
                    help="a parameter overlay file (dotted machine/data keys, e.g. from hil calibrate) on every run, "
                         "after the campaign's own params; repeat for more")
    ap.add_argument("--only", action="append", default=[], metavar="AXIS=VALUE,...",
                    help="run only these values of an axis, e.g. load.mass_kg=0,150,300 or system=prop_1pS "
                         "(repeat for other axes; --dry-run shows the runs)")
    ap.add_argument("--retry-failed", action="store_true", help="run failed runs again (default: keep them)")
    ap.add_argument("--list", action="store_true", help="list the built-in campaigns")
    ap.add_argument("--dry-run", action="store_true", help="print the runs (id, overrides, faults), run nothing")
    ap.add_argument("--junit", metavar="FILE", help="write the runs and their checks as JUnit XML (for CI servers)")
    ap.add_argument("-q", "--quiet", action="store_true")


def command(a) -> int:
    if a.list:
        rows = spec.list_builtin()
        w = max(len(n) for n, *_ in rows)
        for name, text, n, runner in rows:
            print(f"{name:<{w}}  {n:3d} runs ({runner})  {text}")
        return 0
    if not a.campaign:
        raise spec.CampaignError("name a campaign (hil campaign --list) or a campaign file")
    c = spec.load(a.campaign, a.set, a.only, a.params)
    if a.dry_run:
        for p in c.runs:
            faults = " ".join(fault_text(f) for f in p.faults)
            print(f"{p.id}  {' '.join(p.sets)}{'  faults: ' + faults if faults else ''}")
        print(f"{len(c.runs)} runs ({c.runner})")
        return 0
    if a.junit and Path(a.junit).is_dir():
        raise spec.CampaignError(f"--junit {a.junit}: is a directory; give a file name such as junit.xml")
    out = Path(a.out) if a.out else Path("runs") / f"campaign-{c.name}"
    try:
        rows = executors.run(c, out, a.jobs, a.executor, a.retry_failed, quiet=a.quiet)
    except KeyboardInterrupt:
        print("\nhil campaign: interrupted; finished runs are kept, run the same command to resume", file=sys.stderr)
        return 130
    if a.junit:
        write_junit(a.junit, c, out, rows)
    failed = [r for r in rows if r["status"] != "ok"]
    checked = [r for r in rows if r["status"] == "ok" and r.get("verdict") in ("pass", "fail")]
    check_failed = [r for r in checked if r["verdict"] == "fail"]
    if not a.quiet:
        checks = f"; checks: {len(checked) - len(check_failed)} passed, {len(check_failed)} failed" if checked else ""
        print(f"wrote {out / 'results.csv'} and {out / 'report.md'}{'; ' + a.junit if a.junit else ''}; "
              f"{len(rows) - len(failed)} ok, {len(failed)} failed{checks}", file=sys.stderr)
    return 1 if failed else (verdict.EXIT_CHECK_FAILED if check_failed else 0)


def write_junit(path: str, c: spec.Campaign, out: Path, rows: list[dict]) -> None:
    """``--junit FILE``: one JUnit test case per run (its summary.json's checks; a run without one, its row)."""
    cases = []
    for r in rows:
        try:
            s = json.loads((out / "runs" / r["id"] / "summary.json").read_text())
        except (OSError, ValueError):
            s = {"status": r["status"], "failure": r["failure"], "verdict": r.get("verdict")}
        cases.append(verdict.junit_case(s, r["name"], f"hil.campaign.{c.name}", r.get("wall_s"),
                                        properties={"id": r["id"], "overrides": r["overrides"]}))
    verdict.write_junit(path, f"hil campaign {c.name}", cases)
