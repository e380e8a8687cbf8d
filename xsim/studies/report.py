"""``xsim report``: one self-contained HTML report (with Markdown and JSON beside it) from result
documents of ``xsim validate``, ``xsim bench``, ``xsim stability`` and, when given, scoop or
transfer results.

The HTML embeds every image as base64 PNG, so the one file can be mailed or opened anywhere. The
Markdown references the same images as files in ``img/``. 3D renders of each backend's sheet
(hand frame, same roll angle) are drawn with pyvista offscreen when it can render here (checked in
a subprocess first, since a broken OpenGL stack can crash the process); otherwise with matplotlib
3D, and the report says which.

Highlighting: a value outside the stated tolerance (``xsim.studies.select.Tolerances``) or a sim-to-sim
gap beyond it is marked ``bad`` (red), within it ``good`` (green).
"""

from __future__ import annotations

import base64
import datetime as _dt
import html
import io
import json
import math
import subprocess
import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..backends.native_output import captured
from ..io import atomic_write_bytes, atomic_write_text, write_json
from .bench import backend_colour as _colour
from .reference import VALIDATION_DIR
from .select import Tolerances, classify_document

__all__ = ["build_report", "load_documents", "pyvista_can_render", "ReportError"]

REFERENCE_DIR = VALIDATION_DIR / "reference"
TOL = Tolerances()


class ReportError(ValueError):
    """A result file that cannot be read (one line for the user)."""


def load_documents(paths: list[str | Path]) -> list[tuple[Path, dict]]:
    out = []
    for p in paths:
        p = Path(p)
        if not p.is_file():
            raise ReportError(f"result file '{p}' does not exist")
        try:
            doc = json.loads(p.read_text(encoding="utf-8"))
        except json.JSONDecodeError as err:
            raise ReportError(f"result file '{p}' is not valid JSON: {err}") from None
        if not isinstance(doc, dict):
            raise ReportError(f"result file '{p}': expected a JSON object at the top")
        out.append((p, doc))
    return out


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _f(v, spec=".2f") -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, float)):
        return format(v, spec) if math.isfinite(v) else "nan"
    return str(v)


# ---- the page model: sections of tables, images and text, written as HTML and Markdown ---------
@dataclass
class Table:
    title: str
    header: list[str]
    rows: list[list[str]]
    classes: list[list[str]] | None = None  # per cell: "", "good", "bad", "warn"
    note: str = ""


@dataclass
class Image:
    name: str  # file stem
    caption: str
    png: bytes


@dataclass
class Section:
    title: str
    items: list = field(default_factory=list)  # str (paragraph), Table, Image


def _grade(err, tol) -> str:
    if not _finite(err):
        return "bad"
    return "good" if abs(err) <= tol else "bad"


# ---- images -----------------------------------------------------------------------------------
def _png(fig) -> bytes:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80)
    plt.close(fig)
    return buf.getvalue()


def _mpl():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


_PROBE = r"""
import pyvista as pv, numpy as np
pv.OFF_SCREEN = True
p = pv.Plotter(off_screen=True, window_size=(64, 64))
p.add_mesh(pv.Sphere(), color="red")
img = p.screenshot(return_img=True)
p.close()
assert img.std() > 1.0, "blank image"
print("ok")
"""


def pyvista_can_render(timeout_s: float = 90.0) -> tuple[bool, str]:
    """Whether pyvista renders offscreen here (tried in a subprocess); and why not."""
    try:
        r = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return False, f"the pyvista offscreen probe took over {timeout_s:g} s"
    if r.returncode == 0 and "ok" in r.stdout:
        return True, "pyvista offscreen"
    last = (r.stderr.strip().splitlines() or ["exit code %d" % r.returncode])[-1]
    return False, f"pyvista could not render offscreen ({last[:200]})"


def _render_pyvista(sheets: dict[str, tuple[np.ndarray, np.ndarray]], ideal, title: str) -> tuple[bytes, bytes]:
    import pyvista as pv

    pv.OFF_SCREEN = True

    def mesh(v, f):
        faces = np.hstack([np.full((len(f), 1), 3), np.asarray(f)]).ravel()
        return pv.PolyData(np.asarray(v) * 1e3, faces)  # mm

    names = list(sheets)
    cam = [(160, -160, -90), (0, 0, 20), (0, 0, -1)]
    n = len(names)
    p = pv.Plotter(off_screen=True, shape=(1, n), window_size=(360 * n, 380), border=False)
    for i, name in enumerate(names):
        p.subplot(0, i)
        p.add_mesh(mesh(*sheets[name]), color=_colour(name), show_edges=True, edge_color="#333333",
                   line_width=0.5, smooth_shading=False)
        if ideal is not None:
            p.add_mesh(mesh(*ideal), style="wireframe", color="#999999", line_width=0.5, opacity=0.5)
        p.add_text(name, font_size=11, color="black")
        p.camera_position = cam
        p.camera.zoom(1.15)
    p.set_background("white")
    side = p.screenshot(return_img=True)
    p.close()
    q = pv.Plotter(off_screen=True, window_size=(560, 460))
    for name in names:
        q.add_mesh(mesh(*sheets[name]), color=_colour(name), opacity=0.45, show_edges=True,
                   edge_color=_colour(name), line_width=0.6, label=name)
    if ideal is not None:
        q.add_mesh(mesh(*ideal), style="wireframe", color="black", line_width=0.6, opacity=0.6,
                   label="ideal cone")
    q.add_legend(bcolor="white", face="rectangle", size=(0.38, 0.18), loc="upper right")
    q.add_text(title, font_size=10, color="black")
    q.set_background("white")
    q.camera_position = cam
    q.camera.zoom(1.2)
    over = q.screenshot(return_img=True)
    q.close()
    return _array_png(side), _array_png(over)


def _array_png(img: np.ndarray) -> bytes:
    plt = _mpl()
    buf = io.BytesIO()
    plt.imsave(buf, img, format="png")
    return buf.getvalue()


def _render_matplotlib(sheets, ideal, title: str) -> tuple[bytes, bytes]:
    plt = _mpl()
    names = list(sheets)
    n = len(names)
    fig = plt.figure(figsize=(3.6 * n, 3.8))
    for i, name in enumerate(names):
        ax = fig.add_subplot(1, n, i + 1, projection="3d")
        v, f = sheets[name]
        v = np.asarray(v) * 1e3
        ax.plot_trisurf(v[:, 0], v[:, 1], v[:, 2], triangles=f, color=_colour(name), alpha=0.8, linewidth=0.2,
                        edgecolor="#333333")
        if ideal is not None:
            iv = np.asarray(ideal[0]) * 1e3
            ax.scatter(iv[:, 0], iv[:, 1], iv[:, 2], s=1, color="0.5")
        ax.set_title(name)
        ax.view_init(elev=-25, azim=-45)
        ax.set_box_aspect((1, 1, 0.6))
    fig.tight_layout()
    side = _png(fig)
    fig = plt.figure(figsize=(5.5, 4.6))
    ax = fig.add_subplot(projection="3d")
    for name in names:
        v, f = sheets[name]
        v = np.asarray(v) * 1e3
        ax.plot_trisurf(v[:, 0], v[:, 1], v[:, 2], triangles=f, color=_colour(name), alpha=0.35, linewidth=0.1)
        ax.plot([], [], color=_colour(name), label=name)
    ax.legend()
    ax.set_title(title)
    ax.view_init(elev=-25, azim=-45)
    return side, _png(fig)


# ---- sections ---------------------------------------------------------------------------------
def _validate_section(doc: dict, src: Path, renderer: tuple[bool, str], images_out: list) -> Section:
    roll = doc["roll_deg"]
    ideal = doc["ideal"]
    ref = doc.get("reference", {})
    sec = Section(f"Roll {roll:g} deg: shape on every backend ({src.name})")
    sec.items.append(
        f"Developable cone: half-angle {ideal['half_angle_deg']:.2f} deg, rim {ideal['rim_diameter_mm']:.1f} mm, "
        f"depth {ideal['depth_mm']:.1f} mm. Reference: {ref.get('source', ref.get('note', '-'))} "
        f"({ref.get('file', '-')}). Tolerances: half-angle {TOL.half_angle_deg:g} deg, rim {TOL.rim_diameter_mm:g} mm, "
        f"out-of-round {TOL.out_of_round_mm:g} mm.")
    header = ["backend", "half-angle deg", "err cone deg", "err ref deg", "rim mm", "err rim mm", "depth mm",
              "out-of-round mm", "apex offset mm", "axis tilt deg", "wall s", "sim s", "steps", "stable", "settled",
              "drift deg/s"]
    tilts = _axis_tilts(doc)
    rows, classes = [], []
    for name, r in doc["backends"].items():
        if "refused" in r:
            rows.append([name, "refused: " + r["refused"]] + [""] * (len(header) - 2))
            classes.append([""] + ["warn"] + [""] * (len(header) - 2))
            continue
        ei = r.get("error_vs_ideal") or {}
        er = r.get("error_vs_reference") or {}
        rows.append([name, _f(r["half_angle_deg"]), _f(ei.get("half_angle_deg"), "+.2f"),
                     _f(er.get("half_angle_deg"), "+.2f"), _f(r["rim_diameter_mm"]),
                     _f(ei.get("rim_diameter_mm"), "+.2f"), _f(r["depth_mm"]), _f(r["out_of_round_mm"]),
                     _f(r["apex_offset_mm"]), _f(tilts.get(name), ".1f"), _f(r["wall_s"], ".1f"), _f(r["sim_s"]),
                     str(r["steps"]),
                     _f(r["stable"]), _f(r["settled"]), _f(r.get("half_angle_drift_deg_per_s"), "+.2f")])
        classes.append(["", "", _grade(ei.get("half_angle_deg"), TOL.half_angle_deg),
                        _grade(er.get("half_angle_deg"), TOL.half_angle_deg) if er else "", "",
                        _grade(ei.get("rim_diameter_mm"), TOL.rim_diameter_mm), "",
                        _grade(r["out_of_round_mm"], TOL.out_of_round_mm), "", "", "", "", "",
                        "good" if r["stable"] else "bad", "good" if r["settled"] else "bad", ""])
    sec.items.append(Table("results", header, rows, classes,
                           note="axis tilt: angle between the fitted cone axis and the hand axis (held by the mount it "
                                "is near 0; held by the apex alone the sheet hangs tilted, the right shape in the wrong "
                                "pose, which the Chamfer gap below shows)"))
    if doc.get("pairwise"):
        rows, classes = [], []
        for g in doc["pairwise"]:
            rows.append([f"{g['a']} - {g['b']}", _f(g["half_angle_diff_deg"], "+.2f"),
                         _f(g["rim_diameter_diff_mm"], "+.2f"), _f(g["depth_diff_mm"], "+.2f"), _f(g["chamfer_mm"])])
            classes.append(["", _grade(g["half_angle_diff_deg"], TOL.half_angle_deg),
                            _grade(g["rim_diameter_diff_mm"], TOL.rim_diameter_mm), "",
                            _grade(g["chamfer_mm"], TOL.out_of_round_mm)])
        sec.items.append(Table("sim-to-sim gaps (red: beyond the tolerance; Chamfer against the out-of-round tolerance)",
                               ["pair", "half-angle diff deg", "rim diff mm", "depth diff mm", "Chamfer mm"], rows, classes))
    # bar plot of half-angle and rim
    ok = {n: r for n, r in doc["backends"].items() if "refused" not in r}
    if ok:
        plt = _mpl()
        fig, axes = plt.subplots(1, 3, figsize=(10, 3.0), constrained_layout=True)
        for ax, key, ik, unit in ((axes[0], "half_angle_deg", "half_angle_deg", "deg"),
                                  (axes[1], "rim_diameter_mm", "rim_diameter_mm", "mm"),
                                  (axes[2], "out_of_round_mm", None, "mm")):
            vals = [r[key] if _finite(r[key]) else 0.0 for r in ok.values()]
            ax.bar(list(ok), vals, color=[_colour(n) for n in ok])
            if ik:
                ax.axhline(ideal[ik], color="k", ls="--", lw=1, label="ideal cone")
                ax.legend(fontsize=7)
            else:
                ax.axhline(TOL.out_of_round_mm, color="r", ls=":", lw=1, label="tolerance")
                ax.legend(fontsize=7)
            ax.set_title(f"{key.replace('_', ' ')}", fontsize=9)
            ax.set_ylabel(unit)
        sec.items.append(Image(f"validate_roll{roll:g}_bars", f"roll {roll:g}: shape per backend", _png(fig)))
    # 3D renders
    sheets = {n: (np.asarray(r["sheet"]["vertices"]), np.asarray(r["sheet"]["faces"]))
              for n, r in ok.items() if r.get("sheet") and r.get("stable")}
    if sheets:
        ideal_mesh = _ideal_sheet(doc)
        title = f"roll {roll:g} deg, hand frame"
        try:
            if renderer[0]:
                # VTK writes its warnings (no X server, OpenGL fallbacks) straight to the
                # descriptors: kept in the engine messages and the log, off the terminal
                with captured("vtk"):
                    side, over = _render_pyvista(sheets, ideal_mesh, title)
                how = "pyvista offscreen"
            else:
                side, over = _render_matplotlib(sheets, ideal_mesh, title)
                how = f"matplotlib 3D ({renderer[1]})"
        except Exception as err:  # a render failure must not lose the rest of the report
            side, over = _render_matplotlib(sheets, ideal_mesh, title)
            how = f"matplotlib 3D (pyvista failed: {type(err).__name__}: {err})"
        images_out.append(how)
        sec.items.append(Image(f"validate_roll{roll:g}_side", f"each backend's sheet at roll {roll:g} deg, side by side "
                               f"(grey wireframe: the developable cone; rendered with {how})", side))
        sec.items.append(Image(f"validate_roll{roll:g}_overlay", f"all sheets overlaid at roll {roll:g} deg "
                               f"(black wireframe: the developable cone; {how})", over))
    # settings and versions
    rows = []
    for name, r in doc["backends"].items():
        if "refused" in r:
            continue
        rows.append([name, r.get("version", "-"), _settings_text(r.get("settings", {})),
                     "; ".join(f"{d['what']}: asked {d['asked']}, used {d['used']} ({d['why']})"
                               for d in r.get("deviations", [])) or "none"])
    sec.items.append(Table("engines: version, settings used, deviations", ["backend", "version", "settings", "deviations"],
                           rows))
    return sec


def _axis_tilts(doc: dict) -> dict[str, float]:
    """deg: the fitted cone axis against the hand axis (+z of the hand frame), per backend."""
    try:
        from ..metrics import fit_sheet_cone
        from ..scene import parse_scene

        hand = parse_scene(doc["scene"]).hand_model()
    except Exception:
        return {}
    out = {}
    for name, r in doc["backends"].items():
        v = np.asarray((r.get("sheet") or {}).get("vertices", []), float)
        if r.get("stable") and v.shape == hand.mesh.vertices.shape and np.isfinite(v).all():
            fit = fit_sheet_cone(hand, v)
            out[name] = float(np.degrees(np.arccos(min(1.0, abs(float(fit.axis[2]))))))
    return out


def _ideal_sheet(doc: dict):
    try:
        from ..scene import parse_scene

        scene = parse_scene(doc["scene"]) if "scene" in doc else None
        if scene is None:
            return None
        hand = scene.hand_model()
        return hand.cone.positions(hand.mesh), hand.mesh.faces
    except Exception:
        return None


def _settings_text(s: dict) -> str:
    return ", ".join(f"{k}={v}" for k, v in s.items())


def _bench_section(doc: dict, src: Path) -> Section:
    from .bench import plot_bench, summarise

    doc = dict(doc)
    doc["summary"] = summarise(doc)  # recomputed: one source of truth is the cells
    cfg = doc.get("config", {})
    sec = Section(f"Accuracy versus time ({src.name})")
    sec.items.append(
        "One axis at a time around each backend's defaults: mesh rings, then dt / substeps / iterations where the "
        "backend has them; each backend's 'finest' cell combines the finest value of every axis. Errors are against "
        f"the developable cone and against the backend's own finest cell. Gravity: {cfg.get('gravity', True)}.")
    rows, classes = [], []
    front_ids = {i for v in doc["summary"]["by_roll"].values() for i in v["pareto_vs_cone"]}
    for c in sorted(doc["cells"].values(), key=lambda c: (c["roll_deg"], c["backend"], c.get("wall_s") or 0)):
        ok = c.get("status") == "ok"
        rows.append([c["backend"], _f(c["roll_deg"], "g"), c["label"], str(c.get("n_vertices", "-")), c["status"],
                     _f(c.get("half_angle_deg")), _f(c.get("half_angle_err_vs_cone_deg"), "+.2f"),
                     _f(c.get("chamfer_vs_cone_mm")), _f(c.get("half_angle_err_vs_finest_deg"), "+.2f"),
                     _f(c.get("chamfer_vs_finest_mm")), _f(c.get("out_of_round_mm")), _f(c.get("wall_s"), ".1f"),
                     _f(c.get("settled")), "yes" if c["id"] in front_ids else "",
                     (c.get("reason") or "")[:80]])
        classes.append(["", "", "", "", "good" if ok else "bad", "",
                        _grade(c.get("half_angle_err_vs_cone_deg"), TOL.half_angle_deg) if ok else "", "",
                        _grade(c.get("half_angle_err_vs_finest_deg"), TOL.half_angle_deg) if ok else "", "",
                        "", "", "good" if c.get("settled") else "bad", "good" if c["id"] in front_ids else "", ""])
    sec.items.append(Table("speed-accuracy table", ["backend", "roll", "cell", "vertices", "status", "half-angle deg",
                                                    "err cone deg", "Chamfer cone mm", "err finest deg",
                                                    "Chamfer finest mm", "out-of-round mm", "wall s", "settled",
                                                    "Pareto", "reason"], rows, classes))
    rows = []
    for name, per_roll in doc["summary"]["time_to_1deg"].items():
        for roll, v in per_roll.items():
            vc, vf = v.get("vs_cone"), v.get("vs_finest")
            rows.append([name, roll, f"{vc['wall_s']:.1f} s ({vc['label']})" if vc else "never (in this sweep)",
                         f"{vf['wall_s']:.1f} s ({vf['label']})" if vf else "never (in this sweep)"])
    sec.items.append(Table("wall time to a half-angle error of at most 1 degree (cheapest stable, settled cell)",
                           ["backend", "roll", "vs developable cone", "vs own finest"], rows,
                           [["", "", "good" if "never" not in r[2] else "bad", "good" if "never" not in r[3] else "bad"]
                            for r in rows]))
    for roll in sorted({c["roll_deg"] for c in doc["cells"].values()}):
        fig = plot_bench(doc, roll)
        sec.items.append(Image(f"bench_roll{roll:g}", f"speed-accuracy at roll {roll:g} deg (dashed: Pareto front over "
                               "all backends; dotted: 1 degree)", _png(fig)))
    if doc.get("effects"):
        rows, classes = [], []
        for e in doc["effects"].values():
            w, wo = e.get("with", {}), e.get("without", {})
            rows.append([e["backend"], e["effect"], e.get("phase", "-"), e["status"],
                         _f(wo.get("wall_per_sim_s"), ".2f"), _f(w.get("wall_per_sim_s"), ".2f"),
                         _f(e.get("cost_ratio"), ".2f"), (e.get("reason") or "")[:90]])
            classes.append(["", "", "", "good" if e["status"] == "ok" else ("warn" if e["status"] == "refused" else "bad"),
                            "", "", "", ""])
        sec.items.append(Table("cost of optional effects (wall seconds per simulated second, with / without)",
                               ["backend", "effect", "timed phase", "status", "without", "with", "ratio", "reason"],
                               rows, classes,
                               note="roll: the staged roll; hold: balls released into the rolled cup. The bowl in "
                                    "'container_contact' stands under the hand without touching it."))
    rows = [[n, v.get("version") or "-", _settings_text(v.get("default_settings", {})) or v.get("unavailable", "")]
            for n, v in doc.get("versions", {}).items()]
    sec.items.append(Table("engines: version and default settings", ["backend", "version", "default settings"], rows))
    return sec


_STATUS_CLASS = {"ok": "good", "refused": "warn"}


def _stability_section(doc: dict, src: Path) -> Section:
    from .stability import cell_text

    sec = Section(f"Hard-case stability suite ({src.name})")
    stem = "".join(ch if ch.isalnum() else "_" for ch in src.stem)[:40]
    tol = doc.get("tolerances", {})
    cfg = doc.get("config", {})
    sec.items.append(
        f"Every case on every backend (base roll {cfg.get('roll_deg', '-')} deg, rings {cfg.get('rings', '-')}). "
        f"A cell is ok, NaN, blow-up, constraint violation (a link gap over {tol.get('link_gap_mm', '-')} mm), "
        f"penetration (over {tol.get('penetration_mm', '-')} mm or a ball through the sheet), refused (an effect the "
        "backend cannot do) or crash (a backend exception). Cases marked * change numerical settings. The verdict is "
        "about stability; the half-angle and its error against the developable cone are beside it, and a stable "
        f"cell whose half-angle is more than {TOL.half_angle_deg:g} deg off is yellow (stable, wrong shape).")
    backends = cfg.get("backends") or sorted({c["backend"] for c in doc["cells"].values()})
    rows, classes = [], []
    for case, info in doc["cases"].items():
        row = [case + ("" if info.get("default_settings", True) else " *"), info["what"]]
        cls = ["", ""]
        for b in backends:
            c = doc["cells"].get(f"{case}|{b}")
            if c is None:
                row.append("not run")
                cls.append("")
                continue
            row.append(cell_text(c) + (f" ({c['reason'][:70]})" if c.get("reason") and c["status"] != "ok" else ""))
            off = c["status"] == "ok" and _finite(c.get("half_angle_err_deg")) and \
                abs(c["half_angle_err_deg"]) > TOL.half_angle_deg
            cls.append("warn" if off else _STATUS_CLASS.get(c["status"], "bad"))
        rows.append(row)
        classes.append(cls)
    sec.items.append(Table("case x backend", ["case", "what"] + backends, rows, classes))
    sec.items.append(Image(f"stability_{stem}", "status of every cell (numbers in the table above)",
                           _stability_png(doc, backends)))
    # counts per backend
    rows = []
    for b in backends:
        cells = [c for c in doc["cells"].values() if c["backend"] == b]
        counts = {s: sum(c["status"] == s for c in cells) for s in
                  ("ok", "NaN", "blow-up", "constraint violation", "penetration", "refused", "crash", "timeout")}
        rows.append([b] + [str(v) for v in counts.values()])
    sec.items.append(Table("counts", ["backend", "ok", "NaN", "blow-up", "constraint violation", "penetration",
                                      "refused", "crash", "timeout"], rows))
    return sec


_STATUS_COLOURS = {"ok": "#7fc97f", "refused": "#fdd835", "NaN": "#b2182b", "blow-up": "#d6604d",
                   "constraint violation": "#f4a582", "penetration": "#9970ab", "crash": "#404040",
                   "timeout": "#bdbdbd"}


def _stability_png(doc: dict, backends: list[str]) -> bytes:
    plt = _mpl()
    from matplotlib.patches import Patch

    cases = list(doc["cases"])
    fig, ax = plt.subplots(figsize=(2.0 + 1.6 * len(backends), 0.8 + 0.32 * len(cases)), constrained_layout=True)
    for i, case in enumerate(cases):
        for j, b in enumerate(backends):
            c = doc["cells"].get(f"{case}|{b}")
            status = c["status"] if c else "not run"
            ax.add_patch(plt.Rectangle((j, i), 1, 1, color=_STATUS_COLOURS.get(status, "#ffffff"), ec="white"))
            ax.text(j + 0.5, i + 0.5, status, ha="center", va="center", fontsize=7,
                    color="white" if status in ("NaN", "crash", "blow-up") else "black")
    ax.set_xlim(0, len(backends))
    ax.set_ylim(len(cases), 0)
    ax.set_xticks([j + 0.5 for j in range(len(backends))], backends)
    ax.set_yticks([i + 0.5 for i in range(len(cases))],
                  [c + ("" if doc["cases"][c].get("default_settings", True) else " *") for c in cases], fontsize=8)
    ax.tick_params(length=0)
    ax.legend(handles=[Patch(color=v, label=k) for k, v in _STATUS_COLOURS.items()], fontsize=6,
              loc="upper left", bbox_to_anchor=(1.01, 1))
    return _png(fig)


def _select_section(doc: dict, src: Path) -> Section:
    w, task = doc["weights"], doc["task"]
    sec = Section(f"Recommended backend: {doc['choice'] or 'none'} ({src.name})")
    sec.items.append(f"Task '{task['task']}' (needs {', '.join(task['needs'])}); weights accuracy {w['accuracy']:g}, "
                     f"speed {w['speed']:g}, stability {w['stability']:g}; tolerances "
                     + ", ".join(f"{k} {v:g}" for k, v in doc["tolerances"].items()) + ".")
    rows, classes = [], []
    for i, r in enumerate(doc["ranking"], 1):
        rows.append([str(i), r["backend"], _f(r["score"]), _f(r["accuracy"]), _f(r["speed"]), _f(r["stability"]),
                     _f(r["wall_s"], ".1f"), _f(r["eligible"]), _f(r["within_tolerance"]), "; ".join(r["reasons"])])
        classes.append(["", "good" if r["backend"] == doc["choice"] else "", "", "", "", "", "",
                        "good" if r["eligible"] else "bad", "good" if r["within_tolerance"] else "bad", ""])
    sec.items.append(Table("ranking and reasons", ["rank", "backend", "score", "accuracy", "speed", "stability",
                                                   "s / rollout", "eligible", "in tolerance", "reasons"], rows, classes))
    for note in doc.get("notes", []):
        sec.items.append("Note: " + note)
    return sec


def _merge_stability(items: list[tuple[Path, dict]]) -> tuple[dict, Path] | None:
    """Several stability documents (a suite split over runs) as one: cells and cases joined,
    later files winning on the same cell."""
    if not items:
        return None
    if len(items) == 1:
        return items[0][1], items[0][0]
    first = items[0][1]
    doc = {**first, "cases": {}, "cells": {}, "config": dict(first.get("config", {}))}
    backends: list[str] = []
    for _, d in items:
        doc["cases"].update(d.get("cases", {}))
        doc["cells"].update(d.get("cells", {}))
        for b in d.get("config", {}).get("backends", []):
            if b not in backends:
                backends.append(b)
    doc["config"]["backends"] = backends
    name = Path(" + ".join(p.name for p, _ in items))
    return doc, name


def _other_section(doc: dict, src: Path) -> Section:
    sec = Section(f"Other results ({src.name}, {classify_document(doc)})")
    records = []
    if isinstance(doc.get("results"), list):
        records = [r for r in doc["results"] if isinstance(r, dict)]
    elif isinstance(doc.get("backends"), dict):
        records = [{"backend": k, **v} for k, v in doc["backends"].items() if isinstance(v, dict)]
    else:
        records = [doc]
    keys = []
    for r in records:
        for k, v in r.items():
            if (isinstance(v, (int, float, str, bool)) or v is None) and k not in keys:
                keys.append(k)
    keys = keys[:16]
    rows = [[_f(r.get(k), ".3g") if isinstance(r.get(k), float) else _f(r.get(k)) for k in keys] for r in records]
    sec.items.append(Table("scalar fields", keys, rows))
    return sec


def _reference_section(validates: list[dict]) -> Section:
    sec = Section("Reference values and their sources")
    rows = []
    for d in validates:
        ref = d.get("reference", {})
        for k in ("half_angle_deg", "rim_diameter_mm", "depth_mm", "out_of_round_mm"):
            if ref.get(k) is not None:
                rows.append([Path(ref.get("file", "-")).name, f"roll {d['roll_deg']:g}", k, _f(ref[k], ".4g"),
                             ref.get("source", "-")])
    for path in sorted(REFERENCE_DIR.glob("*.toml")):
        try:
            data = tomllib.loads(path.read_text(encoding="utf-8"))
        except (OSError, tomllib.TOMLDecodeError):
            continue
        rows += _reference_rows(path.name, data)
    sec.items.append(Table("every reference value (used in the comparisons above or shipped in validation/reference/)",
                           ["file", "section", "key", "value", "source"], rows))
    return sec


def _reference_rows(fname: str, data: dict) -> list[list[str]]:
    rows = []

    def walk(section: str, node: dict):
        source = node.get("source", "-")
        for k, v in node.items():
            if k in ("source", "kind"):
                continue
            if isinstance(v, dict):
                walk(f"{section}.{k}" if section else k, v)
            elif isinstance(v, list) and v and isinstance(v[0], dict):
                for item in v:
                    label = f"{k} (roll {item['roll_deg']:g})" if "roll_deg" in item else k
                    walk(label, item)
            else:
                rows.append([fname, section or "-", k, json.dumps(v) if isinstance(v, list) else _f(v, ".6g"),
                             source + (f" [{node['kind']}]" if "kind" in node else "")])

    walk("", data)
    return [r for r in rows if r[2] != "roll_deg"]


# ---- writers ----------------------------------------------------------------------------------
CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:24px;color:#222;max-width:1500px}
h1{font-size:22px} h2{font-size:18px;border-bottom:1px solid #ccc;padding-bottom:4px;margin-top:32px}
table{border-collapse:collapse;margin:8px 0 16px 0;font-size:12px}
th,td{border:1px solid #ccc;padding:3px 6px;text-align:right;vertical-align:top}
th{background:#f0f0f0} td:first-child,th:first-child,td:last-child{text-align:left}
td.good{background:#e3f4e3} td.bad{background:#f9d6d5;font-weight:600} td.warn{background:#fff3cd}
caption{caption-side:top;text-align:left;font-weight:600;padding:4px 0}
figure{margin:8px 0 20px 0} figcaption{font-size:12px;color:#555} img{max-width:100%;border:1px solid #eee}
p.note{font-size:12px;color:#555}
"""


def _html(title: str, intro: list[str], sections: list[Section]) -> str:
    out = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>",
           f"<style>{CSS}</style></head><body><h1>{html.escape(title)}</h1>"]
    out += [f"<p>{html.escape(p)}</p>" for p in intro]
    out.append("<ul>" + "".join(f"<li><a href='#s{i}'>{html.escape(s.title)}</a></li>" for i, s in enumerate(sections))
               + "</ul>")
    for i, s in enumerate(sections):
        out.append(f"<h2 id='s{i}'>{html.escape(s.title)}</h2>")
        for item in s.items:
            if isinstance(item, str):
                out.append(f"<p>{html.escape(item)}</p>")
            elif isinstance(item, Table):
                out.append(f"<table><caption>{html.escape(item.title)}</caption><tr>"
                           + "".join(f"<th>{html.escape(h)}</th>" for h in item.header) + "</tr>")
                for r, row in enumerate(item.rows):
                    cls = item.classes[r] if item.classes else [""] * len(row)
                    out.append("<tr>" + "".join(
                        f"<td class='{c}'>{html.escape(str(v))}</td>" if c else f"<td>{html.escape(str(v))}</td>"
                        for v, c in zip(row, list(cls) + [""] * (len(row) - len(cls)))) + "</tr>")
                out.append("</table>")
                if item.note:
                    out.append(f"<p class='note'>{html.escape(item.note)}</p>")
            elif isinstance(item, Image):
                b64 = base64.b64encode(item.png).decode("ascii")
                out.append(f"<figure><img alt='{html.escape(item.caption)}' src='data:image/png;base64,{b64}'>"
                           f"<figcaption>{html.escape(item.caption)}</figcaption></figure>")
    out.append("</body></html>")
    return "\n".join(out)


def _md_cell(v: str) -> str:
    return str(v).replace("|", "\\|").replace("\n", " ")


def _markdown(title: str, intro: list[str], sections: list[Section]) -> str:
    out = [f"# {title}", ""] + [p + "\n" for p in intro]
    for s in sections:
        out += [f"## {s.title}", ""]
        for item in s.items:
            if isinstance(item, str):
                out += [item, ""]
            elif isinstance(item, Table):
                out += [f"**{item.title}**", "", "| " + " | ".join(map(_md_cell, item.header)) + " |",
                        "|" + "---|" * len(item.header)]
                for r, row in enumerate(item.rows):
                    cls = item.classes[r] if item.classes else [""] * len(row)
                    cells = [(f"**{_md_cell(v)}**" if c == "bad" and str(v) else _md_cell(v))
                             for v, c in zip(row, list(cls) + [""] * (len(row) - len(cls)))]
                    out.append("| " + " | ".join(cells) + " |")
                out.append("")
                if item.note:
                    out += [f"_{item.note}_", ""]
            elif isinstance(item, Image):
                out += [f"![{item.caption}](img/{item.name}.png)", "", f"_{item.caption}_", ""]
    return "\n".join(out) + "\n"


def build_report(paths: list[str | Path], out_dir: str | Path, title: str = "xsim report",
                 renderer: tuple[bool, str] | None = None) -> dict:
    """Write ``report.html``, ``report.md`` (+ ``img/``) and ``report.json`` into ``out_dir``."""
    docs = load_documents(paths)
    if not docs:
        raise ReportError("give at least one result file (from xsim validate, bench, stability, scoop)")
    out_dir = Path(out_dir)
    validates = [d for _, d in docs if classify_document(d) == "validate"]
    need_render = any(r.get("sheet") for d in validates for r in d["backends"].values())
    if renderer is None:
        renderer = pyvista_can_render() if need_render else (False, "no sheets to render")
    sections: list[Section] = []
    render_notes: list[str] = []
    kinds = []
    merged_stability = _merge_stability([(p, d) for p, d in docs if classify_document(d) == "stability"])
    for path, doc in docs:
        kind = classify_document(doc)
        kinds.append({"file": str(path), "kind": kind})
        if kind == "stability":
            if merged_stability is not None:  # one table for every stability file, at the first one
                sections.append(_stability_section(*merged_stability))
                merged_stability = None
            continue
        if kind == "validate":
            sections.append(_validate_section(doc, path, renderer, render_notes))
        elif kind == "bench":
            sections.append(_bench_section(doc, path))
        elif kind == "stability":
            sections.append(_stability_section(doc, path))
        elif kind == "select":
            sections.append(_select_section(doc, path))
        else:
            sections.append(_other_section(doc, path))
    sections.append(_reference_section(validates))
    try:
        from importlib.metadata import version as _pkg_version

        xsim_version = _pkg_version("xsim")
    except Exception:
        xsim_version = "(not installed)"

    intro = [f"Generated {_dt.datetime.now().isoformat(timespec='seconds')} by xsim {xsim_version} from "
             + ", ".join(f"{Path(k['file']).name} ({k['kind']})" for k in kinds) + ".",
             "3D renders: " + (", ".join(sorted(set(render_notes))) if render_notes else "none (no sheets)") + ".",
             "Red cells are outside the stated tolerance (half-angle 1 deg, rim 2 mm, out-of-round 2 mm) or failed; "
             "green within it; yellow refused."]
    images = [it for s in sections for it in s.items if isinstance(it, Image)]
    atomic_write_text(out_dir / "report.html", _html(title, intro, sections))
    atomic_write_text(out_dir / "report.md", _markdown(title, intro, sections))
    for im in images:
        atomic_write_bytes(out_dir / "img" / f"{im.name}.png", im.png)
    summary = {
        "kind": "report",
        "title": title,
        "inputs": kinds,
        "renderer": sorted(set(render_notes)),
        "images": [f"img/{im.name}.png" for im in images],
        "sections": [{"title": s.title,
                      "tables": [{"title": t.title, "header": t.header, "rows": t.rows}
                                 for t in s.items if isinstance(t, Table)]} for s in sections],
    }
    write_json(out_dir / "report.json", summary)
    return summary
