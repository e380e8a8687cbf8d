"""Run one backend's contract rows (``tests/backends/test_contract.py``), slow ones included, one
pytest process at a time, and record each row's outcome and time.

    python benchmarks/contract_rows.py --backend mujoco-warp --out reports/mujoco-warp/contract
    python benchmarks/contract_rows.py --backend mujoco-warp --only cup --only hang --timeout-s 1800
    python benchmarks/contract_rows.py --backend mujoco-warp --out reports/mujoco-warp/contract --summary
    python benchmarks/contract_rows.py --backend mujoco-warp --out /tmp/rows --jobs 16   # on a many-core machine
    python benchmarks/contract_rows.py --backend mujoco-warp --out reports/mujoco-warp/contract --merge /tmp/rows.json

The rows are what ``pytest --collect-only -m 'slow or not slow'`` lists for the backend (every
device). Each runs in its own pytest process (``--timeout-s`` each, killed past it), except the
roll-bucket and model-gap rows of one bucket, which share one roll and run in one process. Per
row: passed / failed / xfailed (a known limit) / skipped / error / timeout, pytest's message (the
measured number of a failed or known-limit claim, the reason of a skip), its own seconds as
pytest timed it, and the wall and CPU seconds of its process. ``OUT.json`` is written after every
process (atomically); a row already there is not run again (``--rerun`` runs it anew); rows not
run yet stand as ``not run``. ``OUT.md`` is the table of ``OUT.json`` (``--summary``: only that).
Run it niced on a shared machine: ``nice -n 10 python benchmarks/contract_rows.py ...``.

``--jobs N`` runs N of those processes at once (on a machine with cores to spare; each row is
still its own process and its CPU seconds its own). Every row records the machine it ran on;
``--merge FILE`` takes the rows another run recorded (e.g. on another machine) into ``OUT``:
rows ``OUT`` has already are kept unless ``--rerun``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import signal
import subprocess
import sys
import tempfile
import time
import threading
import xml.etree.ElementTree as ET
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CONTRACT = "tests/backends/test_contract.py"
# rows that share one roll (the contract caches it per process): run together
SHARED_ROLL = ("test_the_roll_reaches_the_developable_cone_at_every_bucket", "test_the_roll_matches_the_models_static_minimum")
OUTCOMES = ("passed", "xfailed", "skipped", "failed", "error", "timeout", "not run")


def _pytest(*args: str) -> list[str]:
    return [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-q", "-m", "slow or not slow", *args]


def row_backend(node: str, names: list[str]) -> str | None:
    """The backend of a contract row's id (``test[BACKEND-...]``): the longest registered name it starts with."""
    param = node.partition("[")[2]
    hits = [n for n in names if param.startswith(f"{n}-")]
    return max(hits, key=len) if hits else None


def collect(backend: str) -> list[str]:
    from xsim.backends.base import registered_backends

    names = registered_backends()
    if backend not in names:
        raise SystemExit(f"--backend {backend!r}: not a registered backend; allowed: {', '.join(names)}")
    out = subprocess.run(_pytest("--collect-only", CONTRACT), cwd=ROOT, capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(f"pytest --collect-only failed:\n{out.stdout[-2000:]}{out.stderr[-2000:]}")
    nodes = [line.strip() for line in out.stdout.splitlines() if line.startswith(CONTRACT + "::")]
    return [n for n in nodes if row_backend(n, names) == backend]


def groups(nodes: list[str]) -> list[list[str]]:
    """One list of node ids per pytest process: the shared-roll rows of one parameter together."""
    out: dict[str, list[str]] = {}
    for n in nodes:
        test, _, param = n.partition("::")[2].partition("[")
        out.setdefault(f"roll[{param}" if test in SHARED_ROLL else n, []).append(n)
    return list(out.values())


def _message(case: ET.Element) -> tuple[str, str]:
    """(outcome, message) of a JUnit testcase."""
    for tag, outcome in (("failure", "failed"), ("error", "error"), ("skipped", "skipped")):
        el = case.find(tag)
        if el is None:
            continue
        kind = el.get("type", "")
        msg = (el.get("message") or "").strip()
        if outcome == "skipped" and kind == "pytest.xfail":
            return "xfailed", msg
        if outcome == "skipped" and msg.startswith("XFAIL"):
            return "xfailed", msg
        if outcome == "failed" and not msg:
            msg = (el.text or "").strip().splitlines()[-1:][0] if el.text else ""
        return outcome, msg
    return "passed", ""


def _wait(pid: int, deadline: float) -> resource.struct_rusage | None:
    """The rusage of child ``pid`` (itself and its reaped children) once it ends; None past ``deadline``."""
    while True:
        done, _, usage = os.wait4(pid, os.WNOHANG)
        if done:
            return usage
        if time.monotonic() > deadline:
            return None
        time.sleep(0.5)


def run_group(nodes: list[str], timeout_s: float) -> dict[str, dict]:
    """Run ``nodes`` in one pytest process; each row's record."""
    with tempfile.TemporaryDirectory() as tmp:
        xml, log_path = Path(tmp) / "junit.xml", Path(tmp) / "log.txt"
        t0 = time.monotonic()
        with open(log_path, "w") as log_file:
            proc = subprocess.Popen(_pytest("-rA", f"--junitxml={xml}", "-o", "junit_family=xunit1", *nodes), cwd=ROOT,
                                    stdout=log_file, stderr=subprocess.STDOUT, text=True, start_new_session=True)
        usage = _wait(proc.pid, t0 + timeout_s)
        timed_out = usage is None
        if timed_out:
            os.killpg(proc.pid, signal.SIGKILL)
            usage = _wait(proc.pid, float("inf"))
        proc.returncode = 0  # reaped here (wait4), not by Popen
        wall = time.monotonic() - t0
        cpu = usage.ru_utime + usage.ru_stime
        log = log_path.read_text(errors="replace")
        cases = {}
        if xml.is_file():
            for case in ET.parse(xml).getroot().iter("testcase"):
                name = f"{case.get('file') or CONTRACT}::{case.get('name')}"
                cases[name] = case
    proc_info = {"process_wall_s": round(wall, 1), "process_cpu_s": round(cpu, 1), "rows_in_process": len(nodes),
                 "machine": machine()}
    out = {}
    for n in nodes:
        key = f"{CONTRACT}::{n.partition('::')[2]}"
        case = cases.get(key)
        if case is None:
            tail = "\n".join(log.strip().splitlines()[-3:])
            out[n] = {"outcome": "timeout" if timed_out else "error",
                      "message": f"no result past {timeout_s:g} s" if timed_out else tail[-500:], **proc_info}
            continue
        outcome, msg = _message(case)
        out[n] = {"outcome": outcome, "message": msg, "row_s": round(float(case.get("time") or 0.0), 1), **proc_info}
    return out


def load(path: Path) -> dict:
    if path.is_file():
        return json.loads(path.read_text())
    return {}


def write(path: Path, doc: dict) -> None:
    from xsim.io import atomic_write_text, dumps_json

    atomic_write_text(path.with_suffix(".json"), dumps_json(doc) + "\n")
    atomic_write_text(path.with_suffix(".md"), markdown(doc) + "\n")


def _cell(text: str) -> str:
    return " ".join(text.replace("|", "/").split())


def markdown(doc: dict) -> str:
    rows, results = doc.get("rows", []), doc.get("results", {})
    counts = {o: 0 for o in OUTCOMES}
    for n in rows:
        counts[results.get(n, {}).get("outcome", "not run")] += 1
    machines = list(dict.fromkeys(r["machine"] for r in results.values() if r.get("machine")))
    where = (f"Machine: {machines[0]}." if len(machines) == 1 else
             "Machines (column m): " + "; ".join(f"{i + 1}: {m}" for i, m in enumerate(machines)) + "."
             if machines else f"Machine: {doc.get('machine', '-')}.")
    lines = [f"# The contract on `{doc['backend']}`, row by row",
             "",
             f"Written by `{doc['command']}` (each row in its own pytest process, niced; "
             f"the roll-bucket and model-gap rows of a bucket share one). {where} "
             f"Backend: {doc.get('version', '-')}.",
             "",
             "Rows: " + ", ".join(f"{counts[o]} {o}" for o in OUTCOMES if counts[o]) + f" (of {len(rows)})."
             + (f" Not run: {doc['not_run_reason']}" if counts["not run"] and doc.get("not_run_reason") else ""),
             "",
             "| row | outcome | measured / why | row s | process wall s / CPU s |" + (" m |" if len(machines) > 1 else ""),
             "| --- | --- | --- | --- | --- |" + (" --- |" if len(machines) > 1 else "")]
    for n in rows:
        r = results.get(n, {"outcome": "not run"})
        test, _, param = n.partition("::")[2].partition("[")
        label = f"`{test}` [{param.rstrip(']')}]"
        proc = f"{r['process_wall_s']:g} / {r['process_cpu_s']:g}" if "process_wall_s" in r else "-"
        if r.get("rows_in_process", 1) > 1:
            proc += f" ({r['rows_in_process']} rows)"
        row_s = f"{r['row_s']:g}" if "row_s" in r else "-"
        m = f" {machines.index(r['machine']) + 1 if r.get('machine') in machines else '-'} |" if len(machines) > 1 else ""
        lines.append(f"| {label} | {r['outcome']} | {_cell(r.get('message', ''))[:600] or '-'} | {row_s} | {proc} |{m}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--backend", required=True)
    p.add_argument("--out", type=Path, required=True, help="OUT.json and OUT.md (the suffix is replaced)")
    p.add_argument("--only", action="append", default=[], help="run only rows whose id contains this (repeatable)")
    p.add_argument("--timeout-s", type=float, default=1800.0, help="per pytest process")
    p.add_argument("--rerun", action="store_true", help="run rows already recorded again")
    p.add_argument("--summary", action="store_true", help="only rewrite OUT.md from OUT.json")
    p.add_argument("--not-run-reason", help="why the rows not run yet were not (kept in OUT.json)")
    p.add_argument("--jobs", type=int, default=1, help="pytest processes at once (default 1)")
    p.add_argument("--merge", type=Path, action="append", default=[],
                   help="take the rows recorded in this OUT.json of another run (repeatable); runs nothing")
    args = p.parse_args(argv)
    if args.timeout_s <= 0:
        print(f"--timeout-s {args.timeout_s:g}: must be > 0", file=sys.stderr)
        return 2
    if args.jobs < 1:
        print(f"--jobs {args.jobs}: must be >= 1", file=sys.stderr)
        return 2
    out = args.out.with_suffix("")
    doc = load(out.with_suffix(".json"))
    if args.not_run_reason is not None and doc:
        doc["not_run_reason"] = args.not_run_reason
    if args.summary:
        if not doc:
            print(f"{out.with_suffix('.json')}: no such file (run the rows first)", file=sys.stderr)
            return 2
        write(out, doc)
        return 0
    for r in doc.get("results", {}).values():  # rows recorded before rows named their machine
        r.setdefault("machine", doc.get("machine", "-"))
    if args.merge:
        return merge(out, doc, args.merge, args.rerun)
    rows = collect(args.backend)
    from xsim.backends.base import get_backend

    doc.update({"backend": args.backend, "rows": rows, "version": get_backend(args.backend).version(),
                "machine": machine(),
                "command": f"nice -n 10 python benchmarks/contract_rows.py --backend {args.backend} --out "
                           f"{out} --timeout-s SECONDS [--only ROW] [--jobs N]"})
    doc.setdefault("results", {})
    todo = [n for n in rows if (not args.only or any(s in n for s in args.only))
            and (args.rerun or n not in doc["results"])]
    # --only's order is the run order (e.g. the longest first where several run at once)
    todo.sort(key=lambda n: min([i for i, s in enumerate(args.only) if s in n], default=0))
    lock = threading.Lock()

    def run(group: list[str]) -> None:
        print(f"running {len(group)} row(s): {group[0].partition('::')[2]}{' ...' if len(group) > 1 else ''}", flush=True)
        got = run_group(group, args.timeout_s)
        with lock:
            for n, r in got.items():
                r["finished"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
                print(f"  {r['outcome']:8s} {r.get('row_s', '-')} s  {n.partition('::')[2]}  {r['message'][:200]}",
                      flush=True)
            doc["results"].update(got)
            write(out, doc)

    with ThreadPoolExecutor(args.jobs) as pool:
        list(pool.map(run, groups(todo)))
    write(out, doc)
    return 0


def merge(out: Path, doc: dict, sources: list[Path], rerun: bool) -> int:
    """Take the rows recorded in ``sources`` (other runs' OUT.json) into ``out``."""
    for src in sources:
        other = load(src.with_suffix(".json"))
        if not other:
            print(f"--merge {src}: no such file", file=sys.stderr)
            return 2
        if doc and other.get("backend") != doc.get("backend"):
            print(f"--merge {src}: backend {other.get('backend')!r}, not {doc.get('backend')!r}", file=sys.stderr)
            return 2
        if not doc:
            doc.update({k: v for k, v in other.items() if k != "results"}, results={})
        taken = 0
        for n, r in other.get("results", {}).items():
            if n in doc["rows"] and (rerun or n not in doc["results"]):
                doc["results"][n] = {**r, "machine": r.get("machine", other.get("machine", "-"))}
                taken += 1
        print(f"{src}: {taken} row(s) taken", flush=True)
    write(out, doc)
    return 0


def machine() -> str:
    """This machine, as a row records it: its cores and its CUDA cards (the rows' device is their own)."""
    cards = _cuda()
    return (f"{os.cpu_count()} CPU cores ({os.uname().machine}), "
            + (f"CUDA cards: {cards}" if cards else "no CUDA card"))


def _cuda() -> int:
    try:
        import warp
    except ImportError:
        return 0
    return warp.get_cuda_device_count()


if __name__ == "__main__":
    sys.exit(main())
