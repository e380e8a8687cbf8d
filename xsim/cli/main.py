"""The ``xsim`` command line (typer + rich). Errors for users are one line and exit code 2."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

try:  # typer >= 0.26 vendors click
    from typer._click import exceptions as click_exc
except ImportError:  # pragma: no cover
    from click import exceptions as click_exc
from rich import box
from rich.markup import escape
from rich.table import Table

from ..backends.base import REGISTRY, BackendUnavailable, get_backend
from ..scene import EFFECTS, SceneError, load_scene, roll_scene
from ..io import atomic_write_text
from ..optimize.objectives import RolloutsRaised
from .common import (ROLL_HELP, UserError, _backends, _fmt, _roll, check_device, check_output_file, console,
                     err_console)

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Cross-validate physics engines on the SCU-Hand soft scooping hand.")


def _print_version(value: bool) -> None:
    if value:
        from importlib.metadata import version

        console.print(f"xsim {version('xsim')}", highlight=False)
        raise typer.Exit()


@app.callback()
def _options(
    version: Annotated[bool, typer.Option("--version", callback=_print_version, is_eager=True,
                                          help="print xsim's version and exit")] = False,
) -> None:
    pass


def _val(v) -> str:
    """A deviation's value for the terminal: floats to 4 significant digits."""
    return format(v, ".4g") if isinstance(v, float) else str(v)


def _with_device(spec, names: list[str], device: str):
    """``spec`` with ``device`` set for every chosen backend that has a device setting."""
    check_device(device)
    with_device = [n for n in names if get_backend(n).can("cuda")]
    if not with_device:
        raise UserError(f"--device {device}: none of the chosen backends ({', '.join(names)}) has a device "
                        "setting (capability cuda)")
    settings = {k: dict(v) for k, v in spec.settings.items()}
    for n in with_device:
        settings.setdefault(n, {})["device"] = device
    return spec.with_updates(settings=settings)


def _natural_width(table: Table) -> int:
    """Columns ``table`` takes when nothing is shrunk or wrapped."""
    import io

    from rich.console import Console
    from rich.measure import Measurement

    probe = Console(width=10_000, file=io.StringIO())
    return Measurement.get(probe, probe.options, table).maximum


def validate_table(doc: dict, wide: bool = False) -> Table:
    """The main table of ``xsim validate``: one row per backend (``wide``: every column)."""
    derived = doc["reference"].get("derived_from_cone", False)
    judged: dict[str, list[str]] = {}
    for name, r in doc["backends"].items():
        if r["verdict"]["against"]:
            judged.setdefault(r["verdict"]["against"], []).append(name)
    against = "; ".join(f"{a} ({', '.join(names)})" for a, names in judged.items()) or "-"
    caption = (f"half-angle, tilt (cone axis from the hand axis), err (the half-angle's error as the verdict judges "
               f"it, against {against}): deg; rim, round (out-of-round): mm; wall: s")
    if not wide and len(judged) > 1:  # the short form: the largest group is "the others"
        most = max(judged, key=lambda a: len(judged[a]))
        against = ", ".join(f"{', '.join(names)} against {a}" for a, names in judged.items() if a != most)
        caption = (f"half-angle, tilt (cone axis from the hand axis), err ({against}, the others against {most}): "
                   "deg; rim, round (out-of-round): mm; wall: s")
    if wide and derived:
        caption += ("; no err ref column: the reference at this roll is the developable cone itself (err ideal), "
                    "pass --reference FILE with measurements")
    t = Table(box=box.SIMPLE_HEAD, caption=caption, collapse_padding=True, pad_edge=False)
    cols = ["backend", "verdict", "half-angle", "rim", "round", "err", "tilt", "wall"]
    if wide:
        cols[5:5] = ["depth mm", "apex offset mm", "err model deg", "err model rim mm", "err ideal deg",
                     *([] if derived else ["err ref deg"])]
        cols += ["settled", "sim s", "steps", "stable", "drift deg/s", "turn deg/s"]
    for col in cols:
        t.add_column(col, justify="left" if col == "verdict" else "right")
    for name, r in doc["backends"].items():
        if "refused" in r:
            t.add_row(name, "refused", *["-"] * (len(cols) - 2))
            continue
        em, ei, er = r.get("error_vs_model") or {}, r["error_vs_ideal"], r["error_vs_reference"]
        cell = {"backend": name, "verdict": r["verdict"]["text" if wide else "kind"], "half-angle": _fmt(r["half_angle_deg"]),
                "rim": _fmt(r["rim_diameter_mm"]),
                "round": _fmt(r["out_of_round_mm"]), "err": _fmt(r["verdict"]["errors"].get("half_angle_deg"), "+.2f"),
                "err model deg": _fmt(em.get("half_angle_deg"), "+.2f"),
                "tilt": _fmt(r["axis_tilt_deg"], ".1f"), "settled": "yes" if r["settled"] else "NO",
                "wall": _fmt(r["wall_s"], ".1f"), "depth mm": _fmt(r["depth_mm"]),
                "apex offset mm": _fmt(r["apex_offset_mm"]), "err model rim mm": _fmt(em.get("rim_diameter_mm"), "+.2f"),
                "err ideal deg": _fmt(ei["half_angle_deg"], "+.2f"),
                "err ref deg": _fmt(er["half_angle_deg"] if er else None, "+.2f"), "sim s": _fmt(r["sim_s"]),
                "steps": str(r["steps"]), "stable": "yes" if r["stable"] else "NO",
                "drift deg/s": _fmt(r["half_angle_drift_deg_per_s"], "+.2f"),
                "turn deg/s": _fmt(r["axis_turn_deg_per_s"], ".1f")}
        t.add_row(*[cell[c] for c in cols])
    return t


def _fit(head: str, items: list[str], width: int) -> str:
    """``head`` and as many of ``items`` as fit ``width`` columns, then how many are left out."""
    line = head + ", ".join(items)
    for k in range(len(items), 0, -1):
        rest = len(items) - k
        line = head + ", ".join(items[:k]) + (f" (+{rest} more)" if rest else "")
        if len(line) <= width:
            return line
    return head + f"{len(items)}"


def _short_why(v: dict) -> list[str]:
    """A verdict's reasons without the target and tolerance each repeats (they are in the table)."""
    import re

    short = [re.sub(r" against \S+ \(tolerance [^)]*\)", "", w) for w in v["why"]]
    return short[:-1] + [f"{short[-1]} against {v['against']}"] if v.get("against") and short != v["why"] else short


def print_validate(doc: dict, wide: bool, out, explain: bool = False) -> None:
    """``xsim validate``'s report of ``doc`` on the rich console ``out``: the table, the gaps and a
    line per backend naming its deviations (``explain``: every deviation and pair in full)."""
    ideal = doc["ideal"]
    out.print(f"roll {doc['roll_deg']:g} deg; developable cone: half-angle {ideal['half_angle_deg']:.2f} deg, "
                  f"rim {ideal['rim_diameter_mm']:.1f} mm, depth {ideal['depth_mm']:.1f} mm", highlight=False)
    snap = next((r["roll_quantisation_deg"] for r in doc["backends"].values() if "roll_quantisation_deg" in r), 0.0)
    if abs(snap) > 1e-9:
        out.print(f"the links realise roll {doc['roll_deg'] + snap:g} deg ({snap:+.2f} deg): they snap to the "
                      f"mesh's {360 / doc['scene']['hand']['sheet']['rim_steps']:g}-degree grid", highlight=False)
    t = validate_table(doc, wide=True)
    natural = _natural_width(t)
    if wide:  # every column uncut, wider than the terminal if need be (e.g. for `less -S`)
        from rich.console import Console

        Console(width=max(out.width, natural), file=out.file, color_system=out.color_system,
                force_terminal=out.is_terminal).print(t)
    else:  # the full table where the terminal is wide enough, else the one that fits 80 columns
        t = t if natural <= out.width else validate_table(doc, wide=False)
        t.show_edge = explain
        out.print(t)
    tol = doc["tolerances"]
    out.print(f"tolerances: half-angle {tol['half_angle_deg']:g} deg, rim {tol['rim_diameter_mm']:g} mm, "
                  f"out-of-round {tol['out_of_round_mm']:g} mm ({tol['from']})" + (
                      "; collapsed: half-angle or depth below half the developable cone's" if explain else ""),
              highlight=False)
    for name, r in doc["backends"].items():
        v = r["verdict"]
        if "refused" in r:
            out.print(f"[yellow]{name} refused:[/] {escape(r['refused'])}")
        elif r.get("failure"):
            out.print(f"[red]{name} failed:[/] {escape(r['failure'])}")
        elif v["why"]:
            colour = "red" if v["fails_check"] else "yellow"
            why = v["why"] if explain else _short_why(v)
            out.print(f"[{colour}]{name} {v['kind']}:[/] {escape('; '.join(why))}", highlight=False)
        if explain:
            for d in r.get("deviations", []):
                out.print(f"[yellow]{name} deviation:[/] " + escape(f"{d['what']}: asked {_val(d['asked'])}, used "
                                                                  f"{_val(d['used'])} ({d['why']})"))
    if not explain:
        with_devs = [(n, [d["what"] for d in r.get("deviations", [])]) for n, r in doc["backends"].items()]
        with_devs = [(n, whats) for n, whats in with_devs if whats]
        if with_devs:
            out.print("deviations from the model (what, asked, used, why: --explain or --json):", highlight=False)
            for n, whats in with_devs:
                out.print(_fit(f"  {n}: ", whats, out.width), markup=False, highlight=False)
    pairs = doc["pairwise"]
    first = next(iter(doc["backends"]), None)
    if pairs and not explain and len(pairs) > 3:  # the gaps to the first row (the model where it ran)
        pairs = [g for g in pairs if first in (g["a"], g["b"])] or pairs
    if pairs:
        left_out = len(doc["pairwise"]) - len(pairs)
        p = Table(title="sim-to-sim gaps" + (f" to {first} (all {len(doc['pairwise'])} pairs: --explain)"
                                             if left_out else ""),
                  box=box.SIMPLE_HEAD, collapse_padding=True, pad_edge=False, show_edge=explain,
                  caption="differences: half-angle deg, rim mm; Chamfer mm: hand frame includes how each cone hangs "
                          "(the tilt column above, which dominates it), shape compares each in its own fitted "
                          "cone's frame" if explain else
                          "deg, mm; Chamfer hand: hand frame, shape: each cone's own frame")
        for col in ("pair", "half-angle", "rim", "Chamfer hand", "Chamfer shape"):
            p.add_column(col, justify="left" if col == "pair" else "right", no_wrap=col == "pair")
        for g in pairs:
            p.add_row(f"{g['a']} - {g['b']}", _fmt(g["half_angle_diff_deg"], "+.2f"),
                      _fmt(g["rim_diameter_diff_mm"], "+.2f"), _fmt(g["chamfer_mm"]),
                      _fmt(g["chamfer_aligned_mm"]))
        out.print(p)
    src = doc["reference"]
    where = src["file"] if explain else Path(src["file"]).name
    out.print(f"reference: {src.get('source', src.get('note'))} ({where})", markup=False, highlight=False)


class _validate_progress:
    """A rich progress display for ``validate``: a row per backend (its bar in simulated time,
    the stage, the ETA); cleared when done. Called with each ``ValidateProgress``."""

    def __enter__(self):
        from rich.progress import BarColumn, Progress, SpinnerColumn, TextColumn
        from rich.table import Column

        self.bar = Progress(SpinnerColumn(), TextColumn("{task.description}", table_column=Column(no_wrap=True)),
                            BarColumn(bar_width=12),
                            TextColumn("{task.fields[status]}"), console=console, transient=True,
                            disable=not console.is_terminal)  # piped output: no blank line where it was
        self.tasks: dict[str, int] = {}
        self.bar.__enter__()
        return self

    def __exit__(self, *exc):
        return self.bar.__exit__(*exc)

    def __call__(self, p) -> None:
        if p.backend not in self.tasks:
            self.tasks[p.backend] = self.bar.add_task(f"{p.backend} {p.index}/{p.n_backends}", total=None,
                                                      status=p.text)
        task = self.tasks[p.backend]
        if p.roll is not None:
            self.bar.update(task, completed=p.roll.sim_s, total=p.roll.total_sim_s, status=p.text)
        elif p.state in ("done", "refused"):
            self.bar.update(task, total=1, completed=1, status=p.text)
        else:
            self.bar.update(task, status=p.text)


@app.command()
def validate(
    roll: Annotated[str, typer.Option(help=ROLL_HELP)] = "60",
    backend: Annotated[Optional[list[str]], typer.Option(help="backend (repeatable); default: all installed")] = None,
    no_gravity: Annotated[bool, typer.Option("--no-gravity", help="switch gravity off (diagnosis)")] = False,
    grip: Annotated[Optional[bool], typer.Option("--grip/--hang", help="--grip: ring 1 and the roller-pinched seam "
                                                 "held on their ideal-cone places, as the real hand's mount holds "
                                                 "them (the roll scene's default); --hang: the apex alone, the "
                                                 "sheet's own shape and hang (diagnosis); default: the scene's own")] = None,
    scene: Annotated[Optional[Path], typer.Option(help="scene file (TOML or JSON) instead of the roll scene")] = None,
    reference: Annotated[Optional[Path], typer.Option(help="reference values (TOML) instead of the shipped ones")] = None,
    json_path: Annotated[Optional[Path], typer.Option("--json", help="write the full result as JSON")] = None,
    device: Annotated[Optional[str], typer.Option(help="compute device of backends that have one (warp): "
                                                       "cpu, cuda or cuda:N")] = None,
    wide: Annotated[bool, typer.Option("--wide", help="every column, however narrow the terminal (default: every "
                                                      "column where they fit, else a table that fits 80 columns)")] = False,
    check: Annotated[bool, typer.Option("--check", help="exit 1 when a backend is refused, unstable, collapsed or "
                                                        "outside tolerance (for CI; not settled alone passes)")] = False,
    explain: Annotated[bool, typer.Option("--explain", help="every deviation in full (what, asked, used, why) and "
                                                            "every sim-to-sim pair")] = False,
) -> None:
    """Roll the hand to rest on each backend and give each a verdict against the model and the others.

    Each is compared with the model's static minimum, the developable cone, the reference values and
    each other."""
    from ..io import write_json
    from ..studies.validate import validate as run_validate

    if json_path is not None:
        check_output_file(json_path, "--json")
    names = _backends(backend)
    if scene is not None:
        spec = load_scene(scene)
        if no_gravity:
            spec = spec.with_updates(**{"effects.gravity": False})
    else:
        spec = roll_scene(_roll(roll), gravity=not no_gravity)
    if grip is not None:
        spec = spec.with_updates(**{"hand.grip": grip})
    if device is not None:
        spec = _with_device(spec, names, device)

    for n in names:  # engines load (and print from C, captured) before the progress display draws
        try:
            get_backend(n)
        except BackendUnavailable:
            pass  # its row says refused
    with _validate_progress() as show:
        doc = run_validate(spec, names, reference, progress=show)

    print_validate(doc, wide, console, explain=explain)
    if json_path is not None:
        write_json(json_path, doc)
        console.print(f"wrote {json_path}")
    if check and not doc["check_passed"]:
        bad = [f"{n} ({r['verdict']['text']})" for n, r in doc["backends"].items() if r["verdict"]["fails_check"]]
        err_console.print(f"xsim: check failed: {', '.join(bad)}", markup=False, highlight=False)
        raise typer.Exit(1)


@app.command()
def backends() -> None:
    """List registered backends, whether installed, versions and the capability table."""
    from ..backends.base import FEATURES

    loaded = {}
    for name in REGISTRY:
        try:
            loaded[name] = get_backend(name)
            console.print(f"{name}: {loaded[name].version()}", markup=False, highlight=False)
        except BackendUnavailable as err:
            loaded[name] = None
            console.print(f"{name}: not installed ({err})", markup=False, highlight=False)
    t = Table(title="capabilities (yes / - ; ? = not installed)")
    t.add_column("effect or feature", no_wrap=True)
    for name in loaded:
        t.add_column(name, justify="center")
    for cap in (*EFFECTS, *FEATURES):
        t.add_row(cap, *[("yes" if b.can(cap) else "-") if b else "?" for b in loaded.values()])
    console.print(t)


SHEET_FILES = (".obj", ".ply")
_HAND_FRAME = "hand frame: the cone's apex (the mount) at the origin, +z the hand axis; metres"


@app.command()
def export(
    out: Annotated[Path, typer.Argument(help="output file: the backend's own model (MJCF .xml for mujoco; "
                                             "the rolled sheet as .obj beside it), or only the sheet as .obj, "
                                             "or as .ply with per-vertex strain")],
    backend: Annotated[str, typer.Option(help="backend whose rolled hand to write")] = "mujoco",
    roll: Annotated[str, typer.Option(help=ROLL_HELP)] = "60",
    scene: Annotated[Optional[Path], typer.Option(help="scene file instead of the roll scene")] = None,
    as_built: Annotated[bool, typer.Option("--as-built", help="write the model as built, before the roll "
                                                              "(the pre-coned disc, no links active)")] = False,
) -> None:
    """Roll the hand to rest and write the engine's model of it and the rolled sheet.

    The model holds the rolled state (MuJoCo: MJCF with keyframe 'state' and the final stage's links
    active); the sheet is in the hand frame, as OBJ (or PLY with per-vertex strain)."""
    from ..metrics import vertex_strain
    from ..roll import roll_to_rest

    if backend not in REGISTRY:
        raise UserError(f"--backend {backend}: unknown; registered: {', '.join(REGISTRY)}")
    sheet_only = out.suffix.lower() in SHEET_FILES
    sheet = out if sheet_only else out.with_suffix(".obj")
    check_output_file(out, "")
    if sheet != out:
        check_output_file(sheet, "")
    spec = load_scene(scene) if scene else roll_scene(_roll(roll))
    engine = get_backend(backend)
    if not sheet_only and not engine.can("export"):
        raise UserError(f"--backend {backend}: cannot write its own model file (capability export); "
                        f"give a {' or '.join(SHEET_FILES)} file for its rolled sheet")
    sim = engine.build(spec)
    if as_built:
        state = f"as built (roll stage 0 of {sim.hand.schedule.steps})"
    else:
        with console.status(f"rolling on {backend}"):
            r = roll_to_rest(sim)
        if not r.stable:
            raise UserError(f"--backend {backend}: the roll failed ({r.failure}); nothing written")
        state = (f"rolled to rest on {backend} {engine.version()}: half-angle {r.half_angle_deg:.2f} deg, "
                 f"rim {r.rim_diameter_mm:.2f} mm, depth {r.depth_mm:.2f} mm, tilt {r.axis_tilt_deg:.1f} deg"
                 f"{'' if r.settled else ' (not settled)'}")
    written = []
    if not sheet_only:
        text, _suffix = sim.export_model()
        written.append(atomic_write_text(out, text))
    x = sim.sheet_in_hand_frame()
    note = f"{spec.name} scene, roll {spec.hand.roll_deg:g} deg, {state}\n{_HAND_FRAME}"
    if sheet.suffix.lower() == ".ply":
        written.append(sim.hand.mesh.export_ply(sheet, x, {"strain": vertex_strain(sim.hand, x)},
                                                note + "\nstrain: mean of (length / rest length - 1) "
                                                       "over the vertex's edges"))
    else:
        written.append(sim.hand.mesh.export_obj(sheet, x, note))
    console.print(state, highlight=False, soft_wrap=True)
    console.print(f"wrote {' and '.join(map(str, written))} ({_HAND_FRAME.split(':')[0]} for the sheet)",
                  highlight=False, soft_wrap=True)


def _terminated(signum, frame) -> None:
    raise SystemExit(128 + signum)  # unwinds like an interrupt: pools stop their workers, files stay whole


def main(argv: list[str] | None = None) -> None:
    """Entry point: typer's usage errors and xsim's own errors become one line, exit code 2; a
    run stopped because every rollout of a generation raised, one line, exit code 1; SIGTERM
    (``kill``, ``timeout``) ends the run as an interrupt does, with exit code 143."""
    import signal

    if argv is None:  # the process's own entry point, not a call from inside Python
        signal.signal(signal.SIGTERM, _terminated)
    try:
        code = app(args=argv, standalone_mode=False)  # a command's typer.Exit(n) comes back as n here
        if isinstance(code, int) and code:
            sys.exit(code)
    except click_exc.NoArgsIsHelpError:
        sys.exit(0)
    except click_exc.UsageError as err:
        err_console.print(f"xsim: error: {err.format_message()}", markup=False, highlight=False, emoji=False)
        sys.exit(2)
    except (UserError, SceneError, BackendUnavailable) as err:
        err_console.print(f"xsim: error: {err}", markup=False, highlight=False, emoji=False)
        sys.exit(2)
    except RolloutsRaised as err:  # not the input's fault: exit 1, the run's files resumable
        err_console.print(f"xsim: stopped: {err}", markup=False, highlight=False, emoji=False)
        sys.exit(1)
    except KeyboardInterrupt:
        err_console.print("xsim: interrupted")
        sys.exit(130)
    except typer.Exit as e:
        sys.exit(e.exit_code)
    except BrokenPipeError:  # output piped into `head` and the like: not an error of ours
        sys.stderr = open(os.devnull, "w")
        sys.exit(0)


# Sub-commands that live in their own modules (each adds its typer commands to ``app``).
from .study import register as _register_study  # noqa: E402
from .scoop import register as _register_scoop  # noqa: E402
from .optimize import register as _register_optimize  # noqa: E402
from .docs import register as _register_docs  # noqa: E402
from .user_container import register as _register_user_container  # noqa: E402

_register_study(app)
_register_scoop(app)
_register_optimize(app)
_register_docs(app)
_register_user_container(app)


if __name__ == "__main__":
    main()
