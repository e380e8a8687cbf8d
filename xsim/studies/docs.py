"""The figure tables of the docs, written from the JSON under ``reports/``.

Every table in ``docs/``, ``README.md`` and ``reports/README.md`` sits between two markers,
``<!-- table:NAME -->`` and ``<!-- /table:NAME -->``; ``python -m xsim.studies.docs`` (or
``xsim docs``) rewrites what lies between them from the table's data files, with a line naming
those files and the command that remakes them. ``--check`` writes nothing and exits 1 when a
committed table differs from what it would write. It only reads JSON: no engine is imported.
"""

from __future__ import annotations

import json
import math
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

ROOT = Path(__file__).resolve().parents[2]
MARKER = re.compile(r"<!-- table:(?P<name>[a-z0-9-]+) -->\n(?P<body>.*?)<!-- /table:(?P=name) -->", re.S)
ROLLS_DEG = (20, 40, 60, 80, 100, 120)
ENGINE_LABEL = {"static": "model (static)", "mujoco": "MuJoCo", "warp": "Warp", "pybullet": "PyBullet",
                "newton": "Newton"}
VALIDATE_ROLLS = "bash benchmarks/validate_rolls.sh grip hang newton"


class DocsError(Exception):
    """A marker names no known table, or a table's data file is missing or malformed."""


@dataclass(frozen=True)
class FigureTable:
    """One generated table: the data files it reads (relative to the repository root), the
    command that remakes them, and the function that renders it (Markdown, no trailing newline)."""

    sources: tuple[str, ...]
    command: str
    render: Callable[[Path], str]


def _load(root: Path, rel: str):
    path = root / rel
    if not path.is_file():
        raise DocsError(f"{rel}: no such data file (remake it with the command beside its table)")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise DocsError(f"{rel}: not valid JSON ({e})") from None


def _f(v, spec: str = ".2f") -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


def _md(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


# ---- roll validation (reports/validation/) -------------------------------------------------------

def _validation(root: Path, hold: str, roll: int) -> dict:
    return _load(root, f"reports/validation/{hold}-roll{roll}.json")


def _shape(r: dict) -> str:
    if "refused" in r:
        return "refused"
    if r.get("failure"):
        return "failed"
    text = f"{_f(r['half_angle_deg'])} / {_f(r['rim_diameter_mm'])} / {_f(r['out_of_round_mm'])}"
    v = r["verdict"]
    return text if v["kind"] == "ok" else f"{text}, {v['text']}"


def _error(r: dict) -> str:
    e = r.get("error_vs_model")
    if not e:
        return "-"
    return " / ".join(_f(e.get(k), "+.2f") for k in ("half_angle_deg", "rim_diameter_mm", "out_of_round_mm"))


def _engine_header(doc: dict, name: str) -> str:
    version = (doc.get("backends", {}).get(name) or {}).get("version")
    label = ENGINE_LABEL.get(name, name)
    return f"{label} {version.split()[-1]}" if version and name != "static" else label


def _roll_shapes(root: Path, hold: str, engines: tuple[str, ...]) -> str:
    docs = {r: _validation(root, hold, r) for r in ROLLS_DEG}
    header = ["roll (ideal half-angle, rim)"] + [_engine_header(docs[60], n) for n in engines]
    rows = []
    for roll, doc in docs.items():
        ideal = doc["ideal"]
        rows.append([f"{roll} ({ideal['half_angle_deg']:.2f}, {ideal['rim_diameter_mm']:.1f})"]
                    + [_shape(doc["backends"][n]) if n in doc["backends"] else "-" for n in engines])
    return _md(header, rows)


def _roll_errors(root: Path, hold: str, engines: tuple[str, ...]) -> str:
    docs = {r: _validation(root, hold, r) for r in ROLLS_DEG}
    header = ["roll"] + [_engine_header(docs[60], n) for n in engines]
    rows = [[str(roll)] + [_error(doc["backends"][n]) if n in doc["backends"] else "-" for n in engines]
            for roll, doc in docs.items()]
    return _md(header, rows)


def _pairwise(root: Path, rel: str) -> str:
    doc = _load(root, rel)
    rows = [[f"{ENGINE_LABEL.get(g['a'], g['a'])} - {ENGINE_LABEL.get(g['b'], g['b'])}",
             _f(g["half_angle_diff_deg"], "+.2f"), _f(g["rim_diameter_diff_mm"], "+.2f"), _f(g["chamfer_mm"]),
             _f(g["chamfer_aligned_mm"])] for g in doc["pairwise"]]
    return _md(["pair", "half-angle deg", "rim mm", "Chamfer, hand frame mm", "Chamfer, cone frame mm"], rows)


def _settled(root: Path, hold: str) -> str:
    docs = {r: _validation(root, hold, r) for r in ROLLS_DEG}
    engines = [n for n in docs[60]["backends"] if n != "static"]
    rows = []
    for roll, doc in docs.items():
        row = [str(roll)]
        for n in engines:
            r = doc["backends"].get(n) or {}
            if "half_angle_deg" not in r:
                row.append("-")
                continue
            row.append(f"{_f(r['axis_tilt_deg'], '.1f')} / {_f(r['axis_turn_deg_per_s'], '.1f')}"
                       f"{'' if r['settled'] else ', not settled'} / {_f(r['wall_s'], '.0f')}")
        rows.append(row)
    return _md(["roll"] + [ENGINE_LABEL.get(n, n) for n in engines], rows)


def _headline(root: Path) -> str:
    """Each backend at roll 60 against the model (mount-held), and one seed scoop."""
    grip = _validation(root, "grip", 60)
    newton = _load(root, "reports/validation/newton-grip-roll60.json")
    scoop = _load(root, "reports/roll-and-scoop/roll-and-scoop.json")["rows"]
    rows = []
    results = dict(grip["backends"])
    results.update({k: v for k, v in newton["backends"].items() if k != "static"})
    for name, r in results.items():
        s = (scoop.get(name) or {}).get("scoop")
        scooped = "-" if s is None else (f"{s['scooped']} / {s['overflow']} / {s['remaining']}"
                                         f" / {s.get('through_sheet', 0)}")
        rows.append([_engine_header(grip if name in grip["backends"] else newton, name),
                     r["verdict"]["kind"] if "verdict" in r else "refused", _shape(r).split(",")[0], _error(r),
                     scooped])
    return _md(["backend", "verdict", "roll 60: half-angle deg / rim mm / out-of-round mm",
                "minus the model", "seed scoop, bowl-medium / 10 balls: scooped / spilled / left / through"],
               rows)


def _roll60_doc(root: Path, backend: str) -> dict:
    """The roll-60 validation document that holds ``backend``'s row (the main run's or a run of its own)."""
    doc = _validation(root, "grip", 60)
    if backend in doc["backends"]:
        return doc
    return _load(root, f"reports/validation/{backend}-grip-roll60.json")


def _deviations(root: Path, backend: str) -> str:
    doc = _roll60_doc(root, backend)
    r = doc["backends"][backend]
    devs = r.get("deviations", [])
    if not devs:
        return "None at roll 60: every material field is built as the model asks."
    return _md(["what", "asked", "used", "why"],
               [[d["title"] if "title" in d else d["what"], _val(d["asked"]), _val(d["used"]), d["why"]]
                for d in devs])


def _val(v) -> str:
    return format(v, ".4g") if isinstance(v, float) else str(v)


def _settings(root: Path, backend: str) -> str:
    s = _roll60_doc(root, backend)["backends"][backend].get("settings") or {}
    return _md(["setting", "default"], [[f"`{k}`", _val(v)] for k, v in s.items()])


# ---- the hard cases and the convergence bench ---------------------------------------------------

def _stability(root: Path, rel: str) -> str:
    from .stability import cell_text

    doc = _load(root, rel)
    engines = doc["config"]["backends"]
    rows = []
    for case, meta in doc["cases"].items():
        mark = "" if meta["default_settings"] else " *"
        cells = []
        for b in engines:
            cell = doc["cells"].get(f"{case}|{b}")
            if cell is None:
                cells.append("-")
                continue
            text = cell_text(cell)
            if cell["status"] not in ("ok", "refused") and cell.get("reason"):
                text = f"**{text}** ({re.sub(r' [(]xsim[.][^)]*[)]', '', cell['reason'].split('; ')[0])})"
            cells.append(text)
        rows.append([f"{case}{mark}", meta["what"], *cells])
    return _md(["case", "what", *engines], rows)


def _convergence(root: Path) -> str:
    doc = _load(root, "reports/bench-warp-convergence.json")
    by_roll: dict[float, dict[tuple, dict]] = {}
    for c in doc["cells"].values():
        s = c["settings_used"]
        key = (s["dt"] * 1e3, s["substeps"], s["iterations"], c["label"])
        by_roll.setdefault(c["roll_deg"], {})[key] = c
    rolls = sorted(by_roll, reverse=True)
    first = by_roll[rolls[0]]
    order = sorted(first, key=lambda k: first[k].get("cpu_s") or math.inf)
    rows = []
    for key in order:
        dt_ms, sub, it, label = key
        name = f" ({label})" if label in ("default", "finest") else ""
        row = [f"{dt_ms:g}, {sub}, {it}{name}", f"{dt_ms * 1e3 / sub:g}"]
        for roll in rolls:
            c = by_roll[roll].get(key)
            if c is None:
                row.append("-")
                continue
            err = " / ".join(_f(c.get(k), "+.2f") for k in ("half_angle_err_vs_model_deg", "rim_err_vs_model_mm",
                                                          "out_of_round_err_vs_model_mm"))
            text = (f"{err}, {_f(c.get('elastic_energy_ratio_vs_model'))}, {_f(c.get('cpu_s'), '.1f')} s"
                    f"{'' if c.get('settled') else ', ns'}")
            row.append(text)
        rows.append(row)
    return _md(["cell: dt ms, substeps, iterations", "h us"] + [f"roll {r:g}" for r in rolls], rows)


# ---- scooping and the studies --------------------------------------------------------------------

def _roll_and_scoop(root: Path) -> str:
    doc = _load(root, "reports/roll-and-scoop/roll-and-scoop.json")
    base = doc["rows"]["mujoco"]["scoop"]["cpu_s"] if "mujoco" in doc["rows"] else None
    rows = []
    for name, r in doc["rows"].items():
        roll, s = r["roll"], r["scoop"]
        rows.append([f"{ENGINE_LABEL.get(name, name)} {doc['versions'].get(name, '-').split()[-1]}",
                     f"{roll['cpu_s']:.1f} / {roll['wall_s']:.1f}", f"{s['cpu_s']:.1f} / {s['wall_s']:.1f}",
                     _f(s["cpu_s"] / base if base else None), f"{s['scooped']} / {s['overflow']} / {s['remaining']} / "
                     f"{s.get('through_sheet', 0)}", s["verdict"]])
    return _md(["backend", "roll 60: CPU / wall s", "seed scoop: CPU / wall s", "scoop CPU / MuJoCo's",
                "scooped / spilled / left / through", "verdict"], rows)


def _sweep(root: Path) -> str:
    rows = _load(root, "reports/scoop-sweep/summary.json")
    by = {(r["backend"], r["container"], r["media"]): r for r in rows}
    engines = list(dict.fromkeys(r["backend"] for r in rows))
    media = list(dict.fromkeys(r["media"] for r in rows))
    containers = list(dict.fromkeys(r["container"] for r in rows))

    def cell(r):
        if r is None:
            return "-"
        if r.get("error"):
            return r["error"]
        through = r.get("through_sheet") or 0
        return (f"{r['scooped']}/{r['overflow']}/{r['remaining']}" + (f"+{through}" if through else "")
                + (" c" if r["collision"] else ""))

    header = ["container"] + [f"{ENGINE_LABEL.get(b, b)} {m.split('-')[0]}" for b in engines for m in media]
    table = _md(header, [[c] + [cell(by.get((b, c, m))) for b in engines for m in media] for c in containers])
    solvers = {}
    for r in rows:
        if not r.get("error"):
            s = _run_file(root, "reports/scoop-sweep", r).get("settings") or {}
            if "solver" in s:
                solvers.setdefault(r["backend"], set()).add(str(s["solver"]))
    notes = "; ".join(f"{ENGINE_LABEL.get(b, b)}'s rows ran its {' and '.join(sorted(v))} solver"
                      for b, v in solvers.items())
    return table + (f"\n\n{notes}." if notes else "")


def _soft_vs_rigid_seed(root: Path) -> str:
    rows = _load(root, "reports/soft-vs-rigid/summary.json")
    engines = list(dict.fromkeys(r["backend"] for r in rows))
    out = []
    for b in engines:
        mine = [r for r in rows if r["backend"] == b and not r.get("error")]
        n = {h: sum(r["n_particles"] for r in mine if r["hand"] == h) for h in ("sheet", "spoon")}
        got = {h: sum(r["scooped"] for r in mine if r["hand"] == h) for h in ("sheet", "spoon")}
        where = [f"{r['container']} {r['scooped']}" for r in mine if r["hand"] == "sheet" and r["scooped"]]
        out.append([ENGINE_LABEL.get(b, b), *(f"{got[h]}/{n[h]} ({100 * got[h] / n[h]:.0f} %)" if n[h] else "-"
                                              for h in ("sheet", "spoon")), ", ".join(where) or "nowhere"])
    return _md(["backend", "soft sheet: scooped", "rigid spoon: scooped", "where the sheet scoops"], out)


def _softrigid(root: Path) -> str:
    doc = _load(root, "reports/soft-vs-rigid-optimised/soft-vs-rigid.json")

    def hand(h: dict) -> str:
        if h.get("state") != "done":
            return h.get("state", "-")
        p = h.get("pours")
        over = f", {p['mean']:.1f} +- {p['std']:.1f}" if p else ""
        return f"{h['seed']['scooped']} / {h['best']['scooped']}{over}"

    rows = [[f"{r['container']} ({r['min_opening_mm']:g} mm{', in range' if r['in_claim_range'] else ''})",
             hand(r["sheet"]), hand(r["spoon"]), _f(r.get("difference_over_pours"), "+.1f")]
            for r in doc["rows"]]
    table = _md(["container (min opening)", "sheet: seed / optimised, over pours", "spoon: seed / optimised, over pours",
                 "sheet - spoon, over pours"], rows)
    totals = []
    for b, t in doc["totals"].items():
        for part, v in t.items():
            totals.append([b, part, str(v["containers"]), f"{v['sheet']}/{v['n']}", f"{v['spoon']}/{v['n']}",
                           f"{v['sheet_seed']} / {v['spoon_seed']}"])
    return table + "\n\n" + _md(["backend", "containers", "n", "sheet optimised", "spoon optimised",
                                 "seed: sheet / spoon"], totals)


def _realgap(root: Path) -> str:
    doc = _load(root, "reports/sim-to-real/mujoco-bowl-medium/realgap.json")
    by = {(r["run_on"], r["task"]): r for r in doc["rows"] if r["optimised_on"] == "mujoco"}
    engines = doc["backends"]
    rows = []
    for task in doc["tasks"]:
        name = task if isinstance(task, str) else task.get("name", task.get("media"))
        cells = []
        real = None
        for b in engines:
            r = by.get((b, name))
            if r is None:
                cells.append("-")
                continue
            real = r["real_mean"]
            spec = "g" if r["unit"] == "balls" else ".1f"
            cells.append(f"{r['mean']:.1f} +- {r['std']:.1f} {r['unit']} "
                         f"({min(r['values']):{spec}}-{max(r['values']):{spec}})")
        gaps = " / ".join(_f((by.get((b, name)) or {}).get("gap"), "+.1f") for b in engines)
        rows.append([name, *cells, _f(real, "g"), gaps])
    return _md(["task", *[f"{ENGINE_LABEL.get(b, b)}, MuJoCo's optimum, mean +- std over pours" for b in engines],
                "real robot (Table II)", "gap " + " / ".join(ENGINE_LABEL.get(b, b) for b in engines)], rows)


SCOOP_GAP = "reports/scoop-gap/scoop-gap.json"
SCOOP_SEEDS = "reports/scoop-seeds/seeds.json"
SCOOP_GAP_CMD = ("xsim scoopgap --optimum reports/optimize-mujoco-bowl-medium-10-balls --engines mujoco,warp "
                 "--seeds 10 --workers 2 --out reports/scoop-gap")
SCOOP_SEEDS_CMD = ("xsim seeds --workers 1 --frames-every 0.3 --out reports/scoop-seeds --cell "
                   "bowl-medium:baseline:0 --cell bowl-medium:no-mount-pitch:0 --cell "
                   "bowl-medium:lift-keeps-pitch:0 --cell bowl-medium:no-lift:0 --cell bowl-medium:speed-0.2:0 "
                   "--cell bowl-medium:solver-cg:0 --cell bowl-medium:balls-20mm:0 --cell bowl-big:baseline:0 "
                   "--cell bowl-big:no-mount-pitch:0 --cell bowl-medium:speed-0.05:0 --cell "
                   "bowl-medium:balls-10mm:0 --cell bowl-medium:apex-offset-0:0 --cell bowl-medium:fill-20:0 --cell "
                   "bowl-medium:roll-60:0 --cell bowl-medium:baseline:1 --cell bowl-medium:no-mount-pitch:1 --cell "
                   "bowl-small:no-mount-pitch:0")


def _scoop_gap(root: Path) -> str:
    """Phase x outcome per engine (``xsim scoopgap``), the second engine minus the first."""
    doc = _load(root, SCOOP_GAP)
    es, labels = doc["engines"], doc["phase_labels"]
    rows = []
    for p in doc["phases"]:
        for o in doc["outcomes"]:
            vals = [doc["phase_outcome"][e][p][o] for e in es]
            if any(vals):
                rows.append([labels[p], o, *vals, f"{vals[1] - vals[0]:+d}" if len(es) > 1 else "-"])
    for o in doc["outcomes"]:
        vals = [doc["totals"][e][o] for e in es]
        rows.append(["all", o, *vals, f"{vals[1] - vals[0]:+d}" if len(es) > 1 else "-"])
    names = [ENGINE_LABEL.get(e, e) for e in es]
    diff = f"{names[1]} - {names[0]}" if len(es) > 1 else "difference"
    return _md(["phase that decided it", "outcome", *[f"{n}, particles over {doc['seeds']} pours" for n in names],
                diff], rows)


def _scoop_gap_exits(root: Path) -> str:
    """How the lost particles left the hand, by the phase they left it in, per engine."""
    doc = _load(root, SCOOP_GAP)
    phases, labels = doc["phases"], doc["phase_labels"]
    rows = []
    for e in doc["engines"]:
        for x in doc["exits"]:
            vals = [doc["exit_phase"][e][x][p] for p in phases]
            if x != "held" and any(vals):
                rows.append([ENGINE_LABEL.get(e, e), x, *vals, sum(vals)])
    return _md(["engine", "how it left", *[labels[p] for p in phases], "all"], rows)


def _scoop_gap_pours(root: Path) -> str:
    """Per pour: each engine's count and the balls it lost, how and when."""
    doc = _load(root, SCOOP_GAP)
    header = ["pour"]
    for e in doc["engines"]:
        header += [f"{ENGINE_LABEL.get(e, e)} scooped", f"{ENGINE_LABEL.get(e, e)}: balls lost, how, when"]
    return _md(header, _pour_rows(doc))


def _pour_rows(doc: dict) -> list[list]:
    labels = doc["phase_labels"]
    rows = []
    for row in doc["pours"]:
        cells = [row["seed"]]
        for e in doc["engines"]:
            groups: dict = {}
            for b in row[e]["lost"]:
                groups.setdefault(f"{b['exit']} in {labels[b.get('left_phase', b['phase'])]}", []).append(b["ball"])
            lost = "; ".join(f"{', '.join(map(str, v))}: {k}" for k, v in groups.items()) or "-"
            cells += [f"{row[e]['scooped']}" + (" (failed)" if row[e]["failure"] else ""), lost]
        rows.append(cells)
    return rows


def _scoop_gap_segments(root: Path) -> str:
    """The segments of the motion where the lost balls left the hand, per engine."""
    from .scoopgap import segment_table

    return "\n".join(segment_table(_load(root, SCOOP_GAP)))


def _scoop_seeds(root: Path) -> str:
    """The seed trajectory with one modelling choice changed per row (``xsim seeds``)."""
    from .seeds import against_baseline

    doc = _load(root, SCOOP_SEEDS)
    rows = []
    for r in doc["rows"]:
        lost = "; ".join(f"{n} {k}" for k, n in r["lost"].items()) or "-"
        rows.append([r["container"], doc["variants"][r["variant"]], r["pour"],
                     f"{r['scooped']}/{r['n']}" + (" (failed)" if r["failure"] else ""), against_baseline(doc, r),
                     lost, "yes" if r["collision"] else "no"])
    return _md(["container", "change against the baseline", "pour", "scooped", "minus the baseline",
                "lost: outcome, how, when", "mount collision"], rows)


def _scoop_seeds_threshold(root: Path) -> str:
    """The scooped count of each seed rollout re-read at other thresholds."""
    doc = _load(root, SCOOP_SEEDS)
    th = doc["thresholds_mm"]
    rows = [[r["container"], r["variant"], r["pour"], *[r["scooped_at_margin_mm"].get(f"{m:g}", "-") for m in th]]
            for r in doc["rows"]]
    return _md(["container", "variant", "pour", *[f"rim + {m:g} mm" for m in th]], rows)


def _run_file(root: Path, folder: str, r: dict) -> dict:
    """The per-run JSON beside a sweep's summary (``benchmarks/scoop_sweep.py`` names it so)."""
    hand = "" if r.get("hand", "sheet") == "sheet" else f"-{r['hand']}"
    pour = f"-seed{r['pour']}" if r.get("pour") else ""
    return _load(root, f"{folder}/{r['backend']}-{r['container']}-{r['media']}{hand}{pour}.json")


def _media_sweep(root: Path, rel: str) -> str:
    rows = _load(root, rel)
    folder = rel.rsplit("/", 1)[0]
    by: dict[str, list[dict]] = {}
    for r in rows:
        if not r.get("error"):
            by.setdefault(r["media"], []).append(r)
    out = []
    for media, rs in by.items():
        g = [r["scooped_g"] for r in rs]
        mean = sum(g) / len(g)
        std = math.sqrt(sum((x - mean) ** 2 for x in g) / (len(g) - 1)) if len(g) > 1 else None
        out.append([media, str(rs[0]["n_particles"]), ", ".join(f"{x:.1f}" for x in g),
                    f"{mean:.1f}" + ("" if std is None else f" +- {std:.1f}"), ", ".join(str(r["pour"]) for r in rs),
                    ", ".join(str(r["overflow"]) for r in rs),
                    ", ".join(_f(_run_file(root, folder, r).get("cpu_s"), ".0f") for r in rs)])
    return _md(["media", "grains", "scooped g, per pour", "mean (+- std)", "pours", "spilled grains",
                "CPU s per scoop"], out)


def _fidelity(root: Path, rel: str) -> str:
    doc = _load(root, rel)
    rows = []
    for name, r in doc["summary"]["levels"].items():
        if name == "faithful":
            rows.append([name, "-", "-", "-", _f(r["cpu_s_per_rollout"], ".1f"), "1"])
            continue
        rho = "undefined" if r["spearman_rho"] is None else f"{r['spearman_rho']:+.2f}"
        rows.append([name, rho, f"{r['top3_overlap']}/3 ({_f(r['top3_overlap_with_ties'], 'd')}/3)",
                     "yes" if r["faithful_best_in_top3"] else "no", _f(r["cpu_s_per_rollout"], ".1f"),
                     "-" if name == "faithful-next-pour" else _f(r["speedup"], ".1f")])
    pick = doc["summary"]["pick_note"]
    return _md(["level", "Spearman rho vs faithful", "top 3 (with ties)", "faithful best in its top 3",
                "CPU s / rollout", "speed-up"], rows) + f"\n\nPick: {pick}."


def _transfer(root: Path) -> str:
    doc = _load(root, "reports/transfer-mujoco-warp/transfer.json")
    engines = doc["backends"]
    rows = []
    for a in engines:
        o = doc["optimised_on"][a]
        rows.append([f"{ENGINE_LABEL.get(a, a)} (best loss {o['best_loss']:+.2f}, {o['evaluations']} rollouts, "
                     f"{o['wall_s']:.0f} s)"] + [f"{doc['cells'][a][b]['scooped']}/{doc['cells'][a][b]['n_particles']}"
                                                 for b in engines])
    real = doc["real_robot"]
    rows.append([f"real robot, {real['optimised_on']} optimum", f"{real['value']:g} {real['unit']}"]
                + [""] * (len(engines) - 1))
    return _md(["optimised on \\ run on", *[ENGINE_LABEL.get(b, b) for b in engines]], rows)


def _ablation(root: Path) -> str:
    doc = _load(root, "reports/ablate-mujoco-10-balls/ablation.json")
    header = [""] + [f"{c} ({doc['containers'][c]})" for c in doc["columns"]]
    rows = []
    for row in doc["rows"]:
        cells = []
        for col in doc["columns"]:
            c = doc["cells"].get(row, {}).get(col)
            paper = doc["paper"].get(row, {}).get(col)
            if c is None:
                cells.append(f"- ({paper})")
                continue
            wall = f", {c['wall_s']:.0f} s" if c.get("wall_s") is not None else ""
            cells.append(f"{c['scooped']} ({paper}){wall}")
        rows.append([row, *cells])
    return _md(header, rows)


ABLATION_SMALL = "reports/ablate-mujoco-10-balls-small/ablation-progress.json"


def _ablation_small(root: Path) -> str:
    """Table I's small column, re-run: each row's best (faithful) with what it left where, the roll
    it chose and how near the mount came to the bowl, beside the earlier run's count and the paper's."""
    doc = _load(root, ABLATION_SMALL)
    old = _load(root, "reports/ablate-mujoco-10-balls/ablation.json")
    rows = []
    for row in doc["rows"]:
        c = doc["cells"].get(row, {}).get("small", {})
        before = old["cells"].get(row, {}).get("small", {}).get("scooped")
        best = c.get("best")
        if c.get("state") == "done" and best:
            gens = f"{c['generations']}" if c.get("generations") else "seed"
            wall = _f(c.get("wall_s", best.get("wall_s")), ".0f")
            clear = _f((best.get("detail") or {}).get("min_mount_clearance_mm"), ".1f")
            rows.append([row, f"{best['scooped']}/{best['n_particles']}", f"{best['overflow']} / {best['remaining']}",
                         f"{best['roll_bucket_deg']:g}", clear, gens, wall, _f(before, "d"), str(doc["paper"][row]["small"])])
        else:
            state = c.get("state", "not started") + (f" (generation {c['generation']})" if c.get("generation") else "")
            rows.append([row, state, "-", "-", "-", "-", "-", _f(before, "d"), str(doc["paper"][row]["small"])])
    return _md(["row (bowl-small)", "scooped", "spilled / left in the bowl", "roll deg", "mount's least clearance mm",
                "generations", "wall s", "earlier run", "paper"], rows)


def _optimize_pair(root: Path) -> str:
    rows = []
    for label, rel in (("faithful", "reports/optimize-mujoco-bowl-medium-10-balls/result.json"),
                       ("multi", "reports/optimize-mujoco-bowl-medium-10-balls-multi/result.json"),
                       ("faithful, rigid spoon", "reports/optimize-mujoco-bowl-medium-10-balls-spoon/result.json")):
        r = _load(root, rel)
        best = r["best"]
        rows.append([label, f"{best['scooped']}/{best['n_particles']}, loss {r['best_loss']:+.2f}",
                     str(r["best_generation"]), str(r["generations_done"]), str(r["evaluations"]),
                     f"{r['wall_s']:.0f}", ", ".join(r.get("stop") or {}) or "-"])
    return _md(["run", "best (faithful)", "found in generation", "generations", "rollouts", "wall s", "stopped by"],
               rows)


def _replays(root: Path) -> str:
    rows = []
    for b in ("warp", "pybullet"):
        r = _load(root, f"reports/optimize-mujoco-bowl-medium-10-balls/transfer-{b}.json")
        rows.append([ENGINE_LABEL[b], f"{r['scooped']}/{r['overflow']}/{r['remaining']}", _f(r.get("loss"), "+.2f"),
                     _f(r.get("wall_s"), ".0f")])
    return _md(["run on", "scooped / spilled / left", "loss", "wall s"], rows)


# ---- the GPU --------------------------------------------------------------------------------------

def _cuda_check(root: Path) -> str:
    rel = "reports/gpu-h200-first-run/warp_cuda_check.txt"
    path = root / rel
    if not path.is_file():
        raise DocsError(f"{rel}: no such data file (remake it with the command beside its table)")
    rows = []
    for line in path.read_text().splitlines():
        m = re.match(r"\s*(cpu|cuda) \(([^)]*)\): (.*)", line)
        if m:
            vals = dict(kv.split(" ", 1) for kv in m.group(3).split(", "))
            rows.append([m.group(1), m.group(2), vals["half_angle_deg"], vals["rim_diameter_mm"],
                         vals["out_of_round_mm"], vals["wall_s"]])
    if not rows:
        raise DocsError(f"{rel}: no 'cpu (...)' or 'cuda (...)' result line")
    return _md(["device", "card or machine", "half-angle deg", "rim mm", "out-of-round mm", "wall s"], rows)


def _scoop_batch(root: Path) -> str:
    rel = "reports/gpu-h200-scoop-batch/bench_scoop.txt"
    path = root / rel
    if not path.is_file():
        raise DocsError(f"{rel}: no such data file (remake it with the command beside its table)")
    lines = [json.loads(line) for line in path.read_text().splitlines() if line.strip().startswith("{")]
    card = next((d for d in lines if "worlds" not in d), {})
    rows = [[str(d["worlds"]), f"{1e3 * d['engine_step_s_per_control_step']:.0f}",
             f"{1e3 * d['observe_s_per_control_step']:.0f}", f"{d['world_control_steps_per_s']:.1f}",
             f"{d['roll_s']:.1f}"] for d in lines if "worlds" in d]
    return _md([f"worlds ({card.get('name', '-')}, Warp {card.get('warp', '-')})", "engine ms / control step",
                "host observation ms / control step", "world control steps / s", "roll s"], rows)


# ---- a backend's contract rows, one pytest process each (benchmarks/contract_rows.py) ------------

CONTRACT_FILE = "tests/backends/test_contract.py"
CONTRACT_OUTCOMES = ("passed", "xfailed", "skipped", "failed", "error", "timeout", "not run")


def _contract(root: Path, rel: str) -> str:
    """Per claim (test) of the contract: how many of its rows came out how, their seconds, and the
    measured number of each row that is not a pass (a known limit's, a failure's, a skip's reason)."""
    doc = _load(root, rel)
    by_test: dict[str, list[tuple[str, dict]]] = {}
    for node in doc["rows"]:
        test, _, param = node.partition("::")[2].partition("[")
        by_test.setdefault(test, []).append((param.rstrip("]"), doc["results"].get(node, {"outcome": "not run"})))
    rows = []
    for test, items in by_test.items():
        counts = {o: sum(r["outcome"] == o for _, r in items) for o in CONTRACT_OUTCOMES}
        seconds = sum(r.get("row_s", 0.0) for _, r in items)
        short = {p: p.removeprefix(doc["backend"] + "-") for p, _ in items}
        notes = [f"{short[p]}: {r['outcome']}, {' '.join(r['message'].split())[:240]}"
                 for p, r in items if r["outcome"] != "passed" and r.get("message")]
        bare = [p for p, r in items if r["outcome"] not in ("passed", "not run") and not r.get("message")]
        notes += [f"{short[p]}: {doc['results'][f'{CONTRACT_FILE}::{test}[{p}]']['outcome']}" for p in bare]
        unrun = [short[p] for p, r in items if r["outcome"] == "not run"]
        if unrun and len(unrun) < len(items):
            notes.append(f"not run: {', '.join(unrun)}")
        rows.append([f"`{test.removeprefix('test_')}`", len(items),
                     ", ".join(f"{n} {o}" for o, n in counts.items() if n),
                     _f(seconds, ".0f") if seconds else "-", "; ".join(notes).replace("|", "/") or "-"])
    table = _md(["claim", "rows", "outcomes", "row s", "rows not passed"], rows)
    unrun = sum(node not in doc["results"] for node in doc["rows"])
    return table + (f"\n\nNot run ({unrun} rows): {doc['not_run_reason']}" if unrun and doc.get("not_run_reason") else "")


SCOOP_SPREAD = "reports/mujoco-warp/scoop-spread-bowl-medium-10-balls-coarse.json"


def _scoop_spread(root: Path) -> str:
    """The seed scoop's counts on MuJoCo C with nudged ball starts (per nudge: the range and each
    run's), beside the MJWarp run and the MuJoCo C / MJWarp pair of the same scoop."""
    doc, pair = _load(root, SCOOP_SPREAD), _load(root, "reports/mujoco-warp/scoop-bowl-medium-10-balls-coarse.json")
    keys = ("scooped", "overflow", "remaining", "through_sheet")

    def span(rs, k):
        v = [r[k] for r in rs]
        return str(v[0]) if min(v) == max(v) else f"{min(v)}-{max(v)} ({', '.join(map(str, v))})"

    rows = []
    for eps in [0.0, *doc["eps_m"]]:
        rs = [r for r in doc["mujoco"] if r["eps_m"] == eps]
        gaps = [r["start_gap_mm"] for r in rs]
        rows.append(["MuJoCo C", _f(eps, "g") if eps else "0", len(rs), *(span(rs, k) for k in keys),
                     f"{_f(min(gaps), '.2g')}-{_f(max(gaps), '.2g')}" if eps else "0"])
    w = doc["mujoco-warp"]
    rows.append(["MJWarp, one world", "0", 1, *(str(w[k]) for k in keys), _f(w["start_gap_mm"], ".2g")])
    for name, runs in (("MuJoCo C (pair)", pair["mujoco"]["runs"][:1]), ("MJWarp, batch of 2 (pair)",
                                                                        pair["mujoco-warp"]["runs"][:1])):
        rows.append([name, "0", 1, *(str(runs[0][k]) for k in keys), "-"])
    return _md(["engine", "nudge eps (m)", "runs", "scooped", "overflow", "remaining", "through sheet",
                "ball gap at the motion's start (mm)"], rows)


GPU_SUMMARY = "reports/gpu/summary.json"
SEED_SPREAD = "reports/warp-cpu/seed-scoop-spread.json"


def _gpu(root: Path) -> dict:
    return _load(root, GPU_SUMMARY)


def _sci(v) -> str:
    return "-" if v is None else f"{v:.3g}"


def _gpu_step_kernels(root: Path) -> str:
    """The one-launch step against the per-launch one, cloth alone, one card, one call."""
    per = _gpu(root)["warp_world_substeps_per_s_per_launch"]
    one = per["one_launch_same_call"]
    rows = []
    for prec in ("float32", "float64"):
        for n in sorted(per.get(prec, {}), key=int):
            a, b = one[prec].get(n), per[prec][n]
            rows.append([prec, n, _sci(a), _sci(b), f"{a / b:.2f}" if a and b else "-"])
    return _md([f"precision ({per['card']})", "worlds", "one-launch world-substeps/s",
                "per-launch world-substeps/s", "one / per"], rows)


def _mjwarp_and_ours(root: Path) -> tuple[dict, dict]:
    """MJWarp's figures and our solver's of the same call (a ratio compares two things timed together)."""
    mj = _gpu(root)["mjwarp_world_steps_per_s"]
    if not mj.get("warp_same_call"):
        raise DocsError(f"{GPU_SUMMARY}: MJWarp's figures lack our solver's of the same call (rerun gpu_summary.py)")
    return mj, mj["warp_same_call"]


def _gpu_side_by_side(root: Path) -> str:
    """Our Warp solver and MJWarp, simulated seconds per wall second over all worlds, one card."""
    mj, ours = _mjwarp_and_ours(root)
    cloth = {p: ours[f"roll60_{p}_world_substeps_per_s"] for p in ("float32", "float64")}
    scoop = {p: ours[f"scoop_{p}_world_steps_per_s"] for p in ("float32", "float64")}
    dt_cloth, dt_mj_roll = 1e-4, 2.5e-4  # a Warp substep, an MJWarp step of the MuJoCo backend's roll model
    rows = []
    for n in sorted(set(cloth["float32"]) | set(mj.get("roll60", {})), key=int):
        w32, w64 = cloth["float32"].get(n), cloth.get("float64", {}).get(n)
        m = mj.get("roll60", {}).get(n)
        s32 = w32 * dt_cloth if w32 else None
        s64 = w64 * dt_cloth if w64 else None
        sm = m * dt_mj_roll if m else None
        rows.append(["roll-60 sheet", n, _f(s32), _f(s64), _f(sm, ".3f") if sm else ("out of memory" if "out of memory" in mj.get("roll60_errors", {}).get(n, "")
                                                       else "-"),
                     f"{s32 / sm:.0f}" if s32 and sm else "-", f"{s64 / sm:.0f}" if s64 and sm else "-"])
    for n in sorted(set(scoop.get("float64", {})) | set(mj.get("scoop", {})), key=int):
        w64, m = scoop.get("float64", {}).get(n), mj.get("scoop", {}).get(n)
        w32 = scoop.get("float32", {}).get(n)
        rows.append(["bowl-medium, 10 balls (engine)", n, _f(w32 * 1e-3) if w32 else "-", _f(w64 * 1e-3) if w64 else "-",
                     _f(m * 1e-3, ".3f") if m else "-", f"{w32 / m:.1f}" if w32 and m else "-",
                     f"{w64 / m:.1f}" if w64 and m else "-"])
    return _md([f"scene ({mj['card']}, one call: `reports/gpu/{mj['source']}`)", "worlds", "Warp f32 sim s / s",
                "Warp f64 sim s / s", "MJWarp sim s / s",
                "f32 / MJWarp", "f64 / MJWarp"], rows)


def _gpu_headline(root: Path) -> str:
    """One line per scene at 1024 worlds: our Warp solver's simulated time per wall second and MJWarp's."""
    mj, ours = _mjwarp_and_ours(root)
    cloth, scoop = ours["roll60_float32_world_substeps_per_s"], ours["scoop_float64_world_steps_per_s"]
    n = "1024"
    rows = [["roll-60 sheet (float32)", _f(cloth[n] * 1e-4), _f(mj["roll60"][n] * 2.5e-4, ".2f"),
             f"{cloth[n] * 1e-4 / (mj['roll60'][n] * 2.5e-4):.0f}x"],
            ["bowl-medium, 10 balls, the engine (float64)", _f(scoop[n] * 1e-3), _f(mj["scoop"][n] * 1e-3),
             f"{scoop[n] / mj['scoop'][n]:.1f}x"]]
    return _md([f"1024 worlds on one {mj['card']}, one call (`reports/gpu/{mj['source']}`)", "Warp (ours) sim s / s",
                "MJWarp sim s / s", "ratio"], rows)


def _gpu_scoop_step(root: Path) -> str:
    """A batched scoop's control step (5 ms simulated): the engine, and the observation on the device
    (the batch's default) against the host's, measured in one call."""
    g = _gpu(root)
    dev, host = g["scoop_control_step_ms"], g.get("scoop_control_step_ms_host_observation", {})
    worlds = sorted(set(dev["engine"]) | set(host.get("engine", {})), key=int)

    def cell(d: dict, key: str | None, n: str, fmt: str) -> str:
        v = (d.get(key, {}) if key else d).get(n)
        return "-" if v is None else format(v, fmt)

    rows = [[n, cell(dev, "engine", n, ".1f"), cell(dev, "observation", n, ".1f"), cell(dev, None, n, ".1f"),
             cell(host, "engine", n, ".1f"), cell(host, "observation", n, ".0f"), cell(host, None, n, ".0f")]
            for n in worlds]
    table = _md([f"worlds ({dev['card']})", "engine ms", "device observation ms", "total ms (device observation)",
                 "engine ms (host run)", "host observation ms", "total ms (host observation)"], rows)
    return table + (f"\n\nDevice observation: `reports/gpu/{dev['source']}`; host observation: "
                    f"`reports/gpu/{host['source']}`." if host and host.get("source") != dev.get("source") else "")


def _gpu_world_state(root: Path) -> str:
    """The one-launch step with each world's state in shared memory and in global memory, timed in
    turn in one call: cloth world-substeps/s per precision and the scoop's control step."""
    g = _gpu(root)
    cloth, step = g.get("warp_world_substeps_per_s_by_world_state"), g.get("scoop_control_step_ms_by_world_state")
    if not cloth and not step:
        raise DocsError(f"{GPU_SUMMARY}: no figures by world state (run gpu_session.sh measure)")
    rows = []
    for prec in ("float32", "float64"):
        by = (cloth or {}).get(prec)
        if by:
            for n in sorted(set(by.get("shared", {})) | set(by.get("global", {})), key=int):
                sh, gl = by.get("shared", {}).get(n), by.get("global", {}).get(n)
                rows.append([f"cloth, {prec}, world-substeps/s", n, _f(sh, ".3g"), _f(gl, ".3g"),
                             "-" if sh is None or gl is None else f"{sh / gl:.2f}"])
    for n in sorted(set((step or {}).get("shared", {})) | set((step or {}).get("global", {})), key=int):
        sh, gl = step.get("shared", {}).get(n), step.get("global", {}).get(n)
        rows.append(["scoop control step, float64, ms (less is faster)", n, _f(sh, ".1f"), _f(gl, ".1f"),
                     "-" if sh is None or gl is None else f"{sh / gl:.2f}"])
    card = (cloth or step)["card"]
    return _md([f"figure ({card}, `reports/gpu/{(cloth or step)['source']}`)", "worlds", "shared", "global",
                "shared / global"], rows)


def _gpu_cmaes(root: Path) -> str:
    """Paper-scale CMA-ES on the card: the seed evaluation and each generation's wall time per popsize."""
    g = _gpu(root).get("optimize_generation_wall_s")
    if not g:
        raise DocsError(f"{GPU_SUMMARY}: no optimize_generation_wall_s (run gpu_session.sh measure with CMA-ES)")
    rows = [[pop, _f(g.get("seed_evaluation", {}).get(pop), ".1f"), len(g[pop]), ", ".join(f"{w:.1f}" for w in g[pop]),
             f"{30 * sum(g[pop]) / len(g[pop]):.0f}"] for pop in sorted((k for k in g if k.isdigit()), key=int)]
    return _md([f"popsize ({g['card']}, `reports/gpu/{g['source']}`)", "seed evaluation s", "generations measured",
                "generation wall s", "30 generations at that rate, s"], rows)


def _cpu_cuda_scoop(root: Path) -> str:
    """The same scoop's counts on the CPU and on the card, beside the CPU's own spread under a 1 nm nudge."""
    g = _gpu(root).get("cpu_cuda_scoop_counts", {})
    spread = _load(root, SEED_SPREAD)["spread"]
    keys = ("scooped", "overflow", "remaining", "through_sheet")
    rows = []
    for what, label in (("seed", "bowl-medium seed"), ("optimum", "the gap study's optimum, friction "
                                                                   f"{g.get('optimum', {}).get('friction')}")):
        entry = g.get(what)
        if not entry:
            continue
        for device, c in entry["counts"].items():
            where = entry["card"] if device.startswith("cuda") else "CPU"
            rows.append([label, f"{device} ({where}, `reports/gpu/{entry['source']}`)", *(str(c[k]) for k in keys)])
    for r in spread["runs"]:
        rows.append(["bowl-medium seed", f"cpu, ball starts nudged by N(0, {_f(r['eps_m'], 'g')} m), rng "
                     f"{r['rng_seed']} (`{SEED_SPREAD}`)" if r["eps_m"] else f"cpu, unnudged (`{SEED_SPREAD}`)",
                     *(str(r[k]) for k in keys)])
    return _md(["scoop (pour 0)", "run", *keys], rows)


MJWARP_VALIDATE = ("reports/mujoco-warp/validate-roll60.json", "reports/mujoco-warp/validate-roll60-cuda.json")
MJWARP_VALIDATE_CARD = "reports/gpu/h200-validate/card.txt"  # nvidia-smi's line of the card the CUDA row ran on


def _mujoco_warp_validate(root: Path) -> str:
    """``xsim validate --roll 60 --backend mujoco-warp`` on Warp's CPU device and on a card."""
    rows = []
    for rel in MJWARP_VALIDATE:
        r = _load(root, rel)["backends"]["mujoco-warp"]
        card = (root / MJWARP_VALIDATE_CARD).read_text().splitlines()[1].split(",")[0].strip()
        where = f"CUDA: {card} (`{Path(MJWARP_VALIDATE_CARD).parent}`)" if r["settings"]["device"] == "cuda" else "Warp's CPU device"
        rows.append([where, r["verdict"]["text"], f"{r['half_angle_deg']:.5f}", f"{r['rim_diameter_mm']:.5f}",
                     f"{r['out_of_round_mm']:.4f}", f"{r['axis_tilt_deg']:.2f}", str(r["steps"]), f"{r['wall_s']:.0f}"])
    return _md(["device", "verdict", "half-angle deg", "rim mm", "out-of-round mm", "tilt deg", "steps", "wall s"], rows)


def _warp_cpu(root: Path, rel: str = "reports/warp-cpu/bench.json") -> str:
    """The Warp solver against an earlier commit's, on the CPU, timed in turn."""
    d = dict(_load(root, rel))
    ref = d.pop("baseline_ref", None)
    rows = []
    for case, r in d.items():
        res = r["runs"]["after"][0]
        if case == "roll":
            what = f"half-angle {res['half_angle_deg']:.4f} deg, rim {res['rim_diameter_mm']:.4f} mm"
        elif case == "rice":
            before = r["runs"]["before"][0]["mean_ball_z_mm"]
            what = f"mean ball height {res['mean_ball_z_mm']:.6f} mm (before {before:.6f})"
        else:
            what = (f"{res['scooped']} scooped / {res['overflow']} spilled / {res['remaining']} left / "
                    f"{res['through_sheet']} through")
        rows.append([case, str(len(r["runs"]["before"])), f"{r['median_cpu_s']['before']:.1f}",
                     f"{r['median_cpu_s']['after']:.1f}", f"{r['before_over_after']:.2f}",
                     "yes" if r["results_equal"] else "NO", what])
    before = f"before ({ref[:7]}): CPU s (median)" if ref else "before: CPU s (median)"
    return _md(["case", "pairs", before, "after: CPU s", "before / after", "results equal", "result"],
               rows)


def _batch_build(root: Path, rel: str = "reports/warp-cpu/batch-build.json") -> str:
    """A batch's host build, phase by phase, against an earlier commit's (wall s, fresh processes)."""
    d = _load(root, rel)
    ref = d["baseline_ref"][:7]
    rows = []
    for r in d["rows"]:
        b, a = r["before"], r["after"]
        rows.append([str(r["worlds"]), *(f"{b[p]:.2f} / {a[p]:.2f}" for p in ("build", "load", "views", "motions", "begin")),
                     f"{b['total_s']:.2f} / {a['total_s']:.2f}", f"{r['ratio_total']:.1f}",
                     f"{b['peak_rss_mb']:.0f} / {a['peak_rss_mb']:.0f}"])
    return _md(["worlds", f"build s ({ref} / now)", "load s", "views s", "motions s", "begin s", "total s",
                "before / after", "peak memory MB"], rows)


GPU_SUMMARY_COMMAND = ("python benchmarks/gpu_summary.py reports/gpu/h200-native reports/gpu/h100-sidebyside "
                       "reports/gpu/h200-check reports/gpu/h200-measure reports/gpu/h200-measure-2 reports/gpu/h100-measure-3")


def _gpu_table(step: str, render: Callable[[Path], str], tree: str | None = None) -> FigureTable:
    """A table of reports/gpu/summary.json, whose figures ``gpu_session.sh STEP`` measures (``tree``:
    the git commit whose tree had that step, for a measurement of code removed since)."""
    at = f" in the tree of git {tree}" if tree else ""
    return FigureTable((GPU_SUMMARY,), f"bash benchmarks/gpu_session.sh {step}{at}, then {GPU_SUMMARY_COMMAND}", render)


SCOOP_SENSITIVITY_MUJOCO = "reports/scoop-sensitivity/sensitivity-mujoco.json"
SCOOP_SENSITIVITY_WARP = "reports/scoop-sensitivity/sensitivity-warp.json"
SCOOP_SENSITIVITY_WARP_OPTIMUM = "reports/scoop-sensitivity/warp-optimum-friction/sensitivity-warp.json"
SCOOP_SENSITIVITY_MUJOCO_OPTIMUM = "reports/scoop-sensitivity/mujoco-optimum/sensitivity-mujoco.json"
SCOOP_SENSITIVITY_WARP_OPTIMUM_ALL = "reports/scoop-sensitivity/warp-optimum/sensitivity-warp.json"


def _scoop_sensitivity(root: Path, rel: str) -> str:
    """One engine's one-at-a-time sensitivity, ranked by the largest change in the mean count."""
    d = _load(root, rel)
    rows, several = [], len(d["base"]) > 1  # name the trajectory of a cell only where there are several
    # a study still running (``--status``) has cells not run yet: last in the ranking, and said so
    for rank, r in enumerate(sorted(d["rows"], key=lambda r: (r["effect"] is None, -(r["effect"] or 0.0))), 1):
        cells = "; ".join(f"{c['trajectory'] + ' ' if several else ''}{c['value']}: " +
                          ("not run" if c["delta"] is None else
                           f"{c['delta']:+.1f} (n {c['n']}"
                           f"{', ' + str(c['flagged']) + ' flagged' if c.get('flagged') else ''})") for c in r["cells"])
        rows.append([str(rank), r["parameter"], f"{r['base']} {r['unit']}", cells,
                     "-" if r["effect"] is None else f"{r['effect']:.1f}"])
    head = f"rank ({d['backend']}, {d['container']}, {d['media']}, {d['pours']} pours)"
    if d.get("rollouts_left"):
        head += f"; {d['rollouts_done']} of {d['rollouts_planned']} rollouts done"
    note = "base " + ", ".join(f"{t} {b['mean']:.1f} +- {b['std']:.1f}" for t, b in d["base"].items())
    return _md([head, "parameter", "scene's value", f"value: change of the mean count ({note})", "largest change"],
               rows)


def _tables() -> dict[str, FigureTable]:
    grip_files = tuple(f"reports/validation/grip-roll{r}.json" for r in ROLLS_DEG)
    hang_files = tuple(f"reports/validation/hang-roll{r}.json" for r in ROLLS_DEG)
    newton = "reports/validation/newton-grip-roll60.json"
    grip_engines = ("static", "mujoco", "warp", "pybullet")
    t = {
        "headline": FigureTable(
            ("reports/validation/grip-roll60.json", newton, "reports/roll-and-scoop/roll-and-scoop.json"),
            f"{VALIDATE_ROLLS}; python benchmarks/roll_and_scoop.py --backend mujoco --backend warp --backend newton "
            "--out reports/roll-and-scoop", _headline),
        "roll-grip": FigureTable(grip_files, VALIDATE_ROLLS, lambda r: _roll_shapes(r, "grip", grip_engines)),
        "roll-grip-error": FigureTable(grip_files, VALIDATE_ROLLS,
                                       lambda r: _roll_errors(r, "grip", grip_engines[1:])),
        "roll-grip-settle": FigureTable(grip_files, VALIDATE_ROLLS, lambda r: _settled(r, "grip")),
        "roll-grip-pairs": FigureTable(("reports/validation/grip-roll60.json",), VALIDATE_ROLLS,
                                       lambda r: _pairwise(r, "reports/validation/grip-roll60.json")),
        "roll-newton": FigureTable((newton,), VALIDATE_ROLLS, lambda r: _pairwise(r, newton)),
        "roll-hang": FigureTable(hang_files, VALIDATE_ROLLS, lambda r: _roll_shapes(r, "hang", grip_engines[:3])),
        "roll-hang-error": FigureTable(hang_files, VALIDATE_ROLLS,
                                       lambda r: _roll_errors(r, "hang", grip_engines[1:3])),
        "roll-hang-settle": FigureTable(hang_files, VALIDATE_ROLLS, lambda r: _settled(r, "hang")),
        "stability": FigureTable(
            ("reports/stability/stability.json",),
            "xsim stability --backend mujoco --backend warp --backend pybullet --cell-timeout-s 900 "
            "--json reports/stability/stability.json", lambda r: _stability(r, "reports/stability/stability.json")),
        "stability-contact-2dt": FigureTable(
            ("reports/stability/stability-mujoco-contact-2dt.json",),
            "xsim stability --backend mujoco with settings.mujoco.contact_solref at 2 dt, the contact cases "
            "(table_press to small_balls_drop) --json reports/stability/stability-mujoco-contact-2dt.json",
            lambda r: _stability(r, "reports/stability/stability-mujoco-contact-2dt.json")),
        "warp-convergence": FigureTable(
            ("reports/bench-warp-convergence.json",),
            "xsim bench --backend warp --roll 80,20 --rings 4 --dt-factors 0.5,1,2 --substeps-factors 0.5,1,2,4 "
            "--iterations-factors 0.5,1,2 --grid substeps,iterations --no-effects --hang "
            "--json reports/bench-warp-convergence.json --plot reports", _convergence),
        "roll-and-scoop": FigureTable(
            ("reports/roll-and-scoop/roll-and-scoop.json",),
            "python benchmarks/roll_and_scoop.py --backend mujoco --backend warp --backend newton "
            "--out reports/roll-and-scoop", _roll_and_scoop),
        "scoop-sweep": FigureTable(("reports/scoop-sweep/summary.json",), "python benchmarks/scoop_sweep.py",
                                   _sweep),
        "soft-vs-rigid-seed": FigureTable(
            ("reports/soft-vs-rigid/summary.json",),
            "python benchmarks/scoop_sweep.py --backend mujoco warp --media 10-balls --hand sheet spoon "
            "--out reports/soft-vs-rigid", _soft_vs_rigid_seed),
        "soft-vs-rigid-optimised": FigureTable(
            ("reports/soft-vs-rigid-optimised/soft-vs-rigid.json",),
            "xsim softrigid --backends mujoco --fidelity multi --pours 10 --out reports/soft-vs-rigid-optimised",
            _softrigid),
        "sim-to-real": FigureTable(
            ("reports/sim-to-real/mujoco-bowl-medium/realgap.json",),
            "xsim realgap --backends mujoco,warp --optimum mujoco=reports/optimize-mujoco-bowl-medium-10-balls "
            "--optimum warp=reports/transfer-mujoco-warp/optimise-warp --seeds 10 --workers 1 "
            "--out reports/sim-to-real/mujoco-bowl-medium", _realgap),
        "scoop-gap": FigureTable((SCOOP_GAP,), SCOOP_GAP_CMD, _scoop_gap),
        "scoop-gap-exits": FigureTable((SCOOP_GAP,), SCOOP_GAP_CMD, _scoop_gap_exits),
        "scoop-gap-pours": FigureTable((SCOOP_GAP,), SCOOP_GAP_CMD, _scoop_gap_pours),
        "scoop-gap-segments": FigureTable((SCOOP_GAP,), SCOOP_GAP_CMD, _scoop_gap_segments),
        "scoop-seeds": FigureTable((SCOOP_SEEDS,), SCOOP_SEEDS_CMD, _scoop_seeds),
        "scoop-sensitivity-mujoco": FigureTable(
            (SCOOP_SENSITIVITY_MUJOCO,), "xsim sensitivity --backend mujoco --container bowl-medium --media 10-balls "
            "--pours 2 --trajectory seed --out reports/scoop-sensitivity",
            lambda r: _scoop_sensitivity(r, SCOOP_SENSITIVITY_MUJOCO)),
        "scoop-sensitivity-warp": FigureTable(
            (SCOOP_SENSITIVITY_WARP,), "xsim sensitivity --backend warp --container bowl-medium --media 10-balls "
            "--pours 2 --trajectory seed --executor batch --batch-size 6 --device cpu --out reports/scoop-sensitivity",
            lambda r: _scoop_sensitivity(r, SCOOP_SENSITIVITY_WARP)),
        "scoop-sensitivity-warp-optimum-friction": FigureTable(
            (SCOOP_SENSITIVITY_WARP_OPTIMUM,), "xsim sensitivity --backend warp --container bowl-medium --media 10-balls "
            "--pours 10 --trajectory optimum --optimum reports/optimize-mujoco-bowl-medium-10-balls --parameter friction "
            "--executor batch --batch-size 7 --device cpu --out reports/scoop-sensitivity/warp-optimum-friction",
            lambda r: _scoop_sensitivity(r, SCOOP_SENSITIVITY_WARP_OPTIMUM)),
        "scoop-sensitivity-mujoco-optimum": FigureTable(
            (SCOOP_SENSITIVITY_MUJOCO_OPTIMUM,), "xsim sensitivity --backend mujoco --container bowl-medium --media "
            "10-balls --pours 4 --trajectory optimum --optimum reports/optimize-mujoco-bowl-medium-10-balls "
            "--out reports/scoop-sensitivity/mujoco-optimum",
            lambda r: _scoop_sensitivity(r, SCOOP_SENSITIVITY_MUJOCO_OPTIMUM)),
        "scoop-sensitivity-warp-optimum": FigureTable(
            (SCOOP_SENSITIVITY_WARP_OPTIMUM_ALL,), "xsim sensitivity --backend warp --container bowl-medium --media "
            "10-balls --pours 3 --trajectory optimum --optimum reports/optimize-mujoco-bowl-medium-10-balls "
            "--executor batch --batch-size 13 --device cpu --out reports/scoop-sensitivity/warp-optimum",
            lambda r: _scoop_sensitivity(r, SCOOP_SENSITIVITY_WARP_OPTIMUM_ALL)),
        "scoop-seeds-threshold": FigureTable((SCOOP_SEEDS,), SCOOP_SEEDS_CMD, _scoop_seeds_threshold),
        "rice-grain-count": FigureTable(
            ("reports/rice-grain-count/summary.json",),
            "python benchmarks/scoop_sweep.py --backend mujoco --container bowl-medium --media rice-150 rice-600 "
            "--params THETA --seeds 3 --out reports/rice-grain-count",
            lambda r: _media_sweep(r, "reports/rice-grain-count/summary.json")),
        "rice-rolling": FigureTable(
            ("reports/rice-rolling/summary.json",),
            "python benchmarks/scoop_sweep.py --backend mujoco --container bowl-medium --media rice "
            "rice-rolling-0.05 rice-rolling-0.2 --params THETA --seeds 2 --out reports/rice-rolling",
            lambda r: _media_sweep(r, "reports/rice-rolling/summary.json")),
        "fidelity-mujoco": FigureTable(
            ("reports/fidelity/mujoco-n30/fidelity-mujoco-bowl-medium-10-balls.json",),
            "xsim fidelity --backend mujoco --n 30 --out reports/fidelity/mujoco-n30",
            lambda r: _fidelity(r, "reports/fidelity/mujoco-n30/fidelity-mujoco-bowl-medium-10-balls.json")),
        "fidelity-warp": FigureTable(
            ("reports/fidelity/warp-n30/fidelity-warp-bowl-medium-10-balls.json",),
            "xsim fidelity --backend warp --n 30 --levels coarse,medium --out reports/fidelity/warp-n30",
            lambda r: _fidelity(r, "reports/fidelity/warp-n30/fidelity-warp-bowl-medium-10-balls.json")),
        "fidelity-mujoco-spoon": FigureTable(
            ("reports/fidelity/mujoco-spoon-n30/fidelity-mujoco-bowl-medium-10-balls-spoon.json",),
            "xsim fidelity --backend mujoco --hand spoon --n 30 --levels coarse-dt2 "
            "--out reports/fidelity/mujoco-spoon-n30",
            lambda r: _fidelity(r, "reports/fidelity/mujoco-spoon-n30/fidelity-mujoco-bowl-medium-10-balls-spoon.json")),
        "optimize": FigureTable(
            ("reports/optimize-mujoco-bowl-medium-10-balls/result.json",
             "reports/optimize-mujoco-bowl-medium-10-balls-multi/result.json",
             "reports/optimize-mujoco-bowl-medium-10-balls-spoon/result.json"),
            "xsim optimize --backend mujoco --container bowl-medium --media 10-balls [--fidelity multi "
            "--cheap-level coarse-dt2 | --hand spoon] --out DIR", _optimize_pair),
        "optimum-replays": FigureTable(
            ("reports/optimize-mujoco-bowl-medium-10-balls/transfer-warp.json",
             "reports/optimize-mujoco-bowl-medium-10-balls/transfer-pybullet.json"),
            "xsim scoop --backend B --container bowl-medium --media 10-balls --params THETA --json FILE", _replays),
        "transfer": FigureTable(
            ("reports/transfer-mujoco-warp/transfer.json",),
            "xsim transfer --backends mujoco,warp --fidelity multi --cheap-level warp=coarse "
            "--out reports/transfer-mujoco-warp", _transfer),
        "ablation": FigureTable(
            ("reports/ablate-mujoco-10-balls/ablation.json",),
            "xsim ablate --backend mujoco --media 10-balls --fidelity multi --out reports/ablate-mujoco-10-balls",
            _ablation),
        "ablation-small": FigureTable(
            (ABLATION_SMALL, "reports/ablate-mujoco-10-balls/ablation.json"),
            "xsim ablate --backend mujoco --media 10-balls --fidelity multi --out reports/ablate-mujoco-10-balls-small "
            "--resume --cell 'small:ROW' (each row), then xsim ablate ... --status", _ablation_small),
        "gpu-scoop-batch": FigureTable(
            ("reports/gpu-h200-scoop-batch/bench_scoop.txt",),
            "python benchmarks/bench_warp_scoop.py --device cuda --worlds 1 10 40 120 --control-steps 60 "
            "--containers bowl-medium", _scoop_batch),
        "cuda-check": FigureTable(("reports/gpu-h200-first-run/warp_cuda_check.txt",),
                                  "python benchmarks/warp_cuda_check.py", _cuda_check),
        "gpu-step-kernels": _gpu_table("native", _gpu_step_kernels, tree="aff0b4f"),
        "gpu-side-by-side": _gpu_table("sidebyside", _gpu_side_by_side),
        "mujoco-warp-scoop-spread": FigureTable(
            (SCOOP_SPREAD, "reports/mujoco-warp/scoop-bowl-medium-10-balls-coarse.json"),
            "python benchmarks/compare_mjwarp.py --rolls --scoop --scoop-spread 3", _scoop_spread),
        "contract-mujoco-warp": FigureTable(
            ("reports/mujoco-warp/contract.json",),
            "nice -n 10 python benchmarks/contract_rows.py --backend mujoco-warp --out reports/mujoco-warp/contract",
            lambda r: _contract(r, "reports/mujoco-warp/contract.json")),
        "warp-cpu": FigureTable(("reports/warp-cpu/bench.json",),
                                "python benchmarks/bench_warp_cpu.py --baseline-ref 00569a7 --pairs 5 --json reports/warp-cpu/bench.json",
                                _warp_cpu),
        "mujoco-warp-validate": FigureTable((*MJWARP_VALIDATE, MJWARP_VALIDATE_CARD),
                                            "python -m xsim validate --roll 60 --backend mujoco-warp --device cpu --json "
                                            "reports/mujoco-warp/validate-roll60.json; on a card: BACKEND=mujoco-warp bash "
                                            "benchmarks/gpu_session.sh validate", _mujoco_warp_validate),
        "warp-batch-build": FigureTable(("reports/warp-cpu/batch-build.json",),
                                        "python benchmarks/bench_batch_build.py --worlds 1024 8192 --json "
                                        "reports/warp-cpu/batch-build.json", _batch_build),
        "warp-cpu-rice": FigureTable(("reports/warp-cpu/rice.json",),
                                     "python benchmarks/bench_warp_cpu.py --cases rice --pairs 2 --baseline-ref aff0b4f "
                                     "--json reports/warp-cpu/rice.json",
                                     lambda r: _warp_cpu(r, "reports/warp-cpu/rice.json")),
        "gpu-headline": _gpu_table("sidebyside", _gpu_headline),
        "gpu-scoop-step": _gpu_table("measure", _gpu_scoop_step),
        "gpu-cmaes": _gpu_table("measure", _gpu_cmaes),
        "gpu-world-state": _gpu_table("measure", _gpu_world_state, tree="aff0b4f"),
        "cpu-cuda-scoop": FigureTable(
            (GPU_SUMMARY, SEED_SPREAD),
            f"bash benchmarks/gpu_session.sh measure, then {GPU_SUMMARY_COMMAND}; python benchmarks/warp_cuda_check.py "
            "--no-roll --spread 3 --spread-eps 1e-9 --optimum reports/scoop-gap/scoop-gap.json --optimum-friction 0.3 "
            f"--scoop-devices cpu --json {SEED_SPREAD}", _cpu_cuda_scoop),
    }
    t["deviations-static"] = FigureTable(("reports/validation/grip-roll60.json",), VALIDATE_ROLLS,
                                         lambda r: _deviations(r, "static"))
    for b in ("mujoco", "warp", "pybullet", "newton"):
        src = (newton,) if b == "newton" else ("reports/validation/grip-roll60.json",)
        t[f"deviations-{b}"] = FigureTable(src, VALIDATE_ROLLS, lambda r, b=b: _deviations(r, b))
        t[f"settings-{b}"] = FigureTable(src, VALIDATE_ROLLS, lambda r, b=b: _settings(r, b))
    return t


TABLES = _tables()


def block(name: str, root: Path = ROOT) -> str:
    """What stands between the markers of table ``name``: the table, then its sources and command."""
    if name not in TABLES:
        raise DocsError(f"table '{name}': no such table (known: {', '.join(sorted(TABLES))})")
    t = TABLES[name]
    files = ", ".join(f"`{s}`" for s in t.sources)
    return f"{t.render(root)}\n\nData: {files}; remade by `{t.command}`.\n"


def rewrite(text: str, root: Path = ROOT) -> tuple[str, list[str]]:
    """``text`` with every marked table regenerated, and the names of the tables it holds."""
    names: list[str] = []

    def one(m: re.Match) -> str:
        names.append(m["name"])
        return f"<!-- table:{m['name']} -->\n{block(m['name'], root)}<!-- /table:{m['name']} -->"

    return MARKER.sub(one, text), names


def doc_files(root: Path = ROOT) -> list[Path]:
    """The Markdown files that hold generated tables: README.md, reports/README.md and docs/."""
    return [root / "README.md", root / "reports" / "README.md", *sorted((root / "docs").rglob("*.md"))]


def run(root: Path = ROOT, check: bool = False) -> list[str]:
    """Regenerate (or, with ``check``, compare) every table; returns what differs or was rewritten."""
    from ..io import atomic_write_text

    changed = []
    for path in doc_files(root):
        if not path.is_file():
            continue
        old = path.read_text()
        new, names = rewrite(old, root)
        if new != old:
            rel = path.relative_to(root)
            stale = [n for n, a, b in zip(names, MARKER.finditer(old), MARKER.finditer(new)) if a[0] != b[0]]
            changed.append(f"{rel}: {', '.join(stale)}")
            if not check:
                atomic_write_text(path, new)
    return changed


def main(argv: list[str] | None = None, root: Path = ROOT) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m xsim.studies.docs", description=__doc__.splitlines()[0])
    p.add_argument("--check", action="store_true", help="write nothing; exit 1 when a committed table differs")
    args = p.parse_args(argv)
    try:
        changed = run(root, check=args.check)
    except DocsError as e:
        print(f"xsim docs: {e}", file=sys.stderr)
        return 2
    verb = "differs from its data" if args.check else "rewritten"
    for c in changed:
        print(f"{verb}: {c}")
    if not changed:
        print("every table matches its data")
    return 1 if (changed and args.check) else 0


if __name__ == "__main__":
    sys.exit(main())
