"""What a finished optimisation shows: its result (``OptimizeResult``), written as
``result.json``, ``result.md`` and the convergence plot ``convergence.png`` in its run folder."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

from .fidelity import FAITHFUL
from ..io import atomic_write_bytes, atomic_write_text, write_json
from ..scoop.trajectory import THETA_NAMES

__all__ = ["OptimizeResult", "STOP_WORDS", "result_markdown", "convergence_plot", "write_result_files"]


@dataclass
class OptimizeResult:
    """The best candidate, its trajectory and terms, the seed's score, and every generation."""

    best_theta: dict
    best_loss: float
    best: dict  # Evaluation.as_dict() of the best candidate
    best_generation: int
    trajectory: dict  # ScoopTrajectory.to_dict() of the best
    seed_evaluation: dict | None
    history: list[dict]
    evaluations: int
    penalised: int
    generations_done: int
    stop: dict
    wall_s: float  # summed over every session of the run (resumes included)
    manifest: dict
    run_dir: str | None = None
    executor: dict = field(default_factory=dict)
    # each resume that raised the budget: {"generations_from", "generations_to", "at_generation"}
    budget_extensions: list[dict] = field(default_factory=list)
    # the fidelity plan and, for multi, the cheap and faithful evaluations' bookkeeping (module doc)
    fidelity: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return asdict(self)


STOP_WORDS = {"ftarget": "the loss's floor reached", "maxiter": "CMA-ES maxiter",
               "generations": "the budget's generations"}


def result_markdown(r: OptimizeResult) -> str:
    p = r.manifest["problem"]
    b = r.best
    lines = [f"# xsim optimize: {p['container']}, {p['media']}, {p['backend']}", "",
             f"popsize {r.manifest['budget']['popsize']}, generations {r.generations_done}/"
             f"{r.manifest['budget']['generations']}, seed {r.manifest['budget']['seed']}, "
             f"evaluations {r.evaluations} ({r.penalised} penalised), wall {r.wall_s:.1f} s", "",
             "stopped by: " + ", ".join(STOP_WORDS.get(k, k) + f" ({v})" for k, v in r.stop.items()), "",
             *[f"extended on resume: generations {e['generations_from']} -> {e['generations_to']} "
               f"(after generation {e['at_generation']})" for e in r.budget_extensions],
             *([""] if r.budget_extensions else []),
             *_fidelity_lines(r.fidelity),
             "| | " + " | ".join(THETA_NAMES) + " | scooped | overflow | collision | unreached | loss |",
             "|---" * (len(THETA_NAMES) + 6) + "|"]

    def row(label, ev):
        th = " | ".join(f"{v:.6g}" for v in ev["theta"])
        return (f"| {label} | {th} | {ev['scooped']}/{ev['n_particles']} | {ev['overflow']} | {ev['collision']} | "
                f"{ev['unreached']} | {ev['loss']:+.4f} |")

    multi = r.fidelity.get("mode") == "multi"
    tag = " (faithful)" if multi else (f" ({r.fidelity['cheap_level']})" if r.fidelity.get("mode") == "cheap" else "")
    if r.seed_evaluation:
        lines.append(row("seed" + tag, r.seed_evaluation))
    if multi and r.fidelity.get("seed_evaluation_cheap"):
        lines.append(row(f"seed ({r.fidelity['cheap_level']})", r.fidelity["seed_evaluation_cheap"]))
    lines.append(row(f"best (generation {r.best_generation}){tag}", b))
    if multi:
        for t in r.fidelity.get("final_top3", []):
            lines.append(row(f"final top 3: generation {t['generation']} #{t['index']}, {r.fidelity['cheap_level']} "
                             f"loss {t['cheap_loss']:+.4f}; faithful", t["faithful"]))
    return "\n".join(lines) + "\n"


def _fidelity_lines(f: dict) -> list[str]:
    if not f or f.get("mode", FAITHFUL) == FAITHFUL:
        return []
    if f["mode"] == "cheap":
        return [f"fidelity cheap: searched and scored on level {f['cheap_level']} ({_updates_text(f)}); every loss "
                "here is that level's", ""]
    n = f.get("evaluations", {})
    return [f"fidelity multi: searched on level {f['cheap_level']} ({_updates_text(f)}); each generation's best and "
            f"the final top 3 re-evaluated on faithful; the best, the plot and the stop at the floor use the faithful "
            f"numbers; rollouts: {n.get('cheap', 0)} cheap, {n.get('faithful', 0)} faithful", ""]


def _updates_text(f: dict) -> str:
    return ", ".join(f"{k}={v}" for k, v in f.get("cheap_updates", {}).items())


def convergence_plot(history: list[dict], path: Path, seed_loss: float | None = None, title: str = "",
                     final_best: float | None = None) -> Path:
    """Best-so-far and per-generation best/median loss against generation (PNG). A multi-fidelity
    run (records with "cheap"): the faithful best so far and generation bests, the cheap level's
    generation best and median beside them, and ``final_best`` (after the final top 3)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g = [h["generation"] for h in history]
    fig, ax = plt.subplots(figsize=(6, 4), dpi=110)
    multi = bool(history) and "cheap" in history[0]
    word = " (faithful)" if multi else ""
    ax.plot(g, [h["best_so_far_loss"] for h in history], "-", lw=2, label="best so far" + word)
    ax.plot(g, [h["best_loss"] for h in history], ".", label="generation best" + word)
    if multi:
        level = history[0]["cheap"]["level"]
        ax.plot(g, [h["cheap"]["best_loss"] for h in history], "+", ms=5, label=f"generation best ({level})")
        ax.plot(g, [h["cheap"]["median_loss"] for h in history], "x", ms=4, label=f"generation median ({level})")
        if final_best is not None:
            ax.plot([g[-1]], [final_best], "k*", ms=9, label="best after the final top 3 (faithful)")
    else:
        ax.plot(g, [h["median_loss"] for h in history], "x", ms=4, label="generation median")
    pen = [(h["generation"], h["penalised"]) for h in history if h["penalised"]]
    if pen:
        ax.plot([p[0] for p in pen], [h["best_so_far_loss"] for h in history if h["penalised"]], "rv",
                label="generation with penalised rollouts")
    if seed_loss is not None:
        ax.axhline(seed_loss, color="grey", ls="--", label="seed trajectory")
    ax.set_xlabel("generation")
    ax.set_ylabel("loss (lower is better)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    buf = __import__("io").BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())


def write_result_files(r: OptimizeResult, out: Path) -> None:
    doc = r.as_dict()
    write_json(out / "result.json", doc)
    atomic_write_text(out / "result.md", result_markdown(r))
    if r.history:
        p = r.manifest["problem"]
        seed_loss = r.seed_evaluation["loss"] if r.seed_evaluation else None
        mode = r.fidelity.get("mode", FAITHFUL)
        level = "" if mode == FAITHFUL else f", fidelity {mode} ({r.fidelity['cheap_level']})"
        convergence_plot(r.history, out / "convergence.png", seed_loss,
                         f"{p['container']} {p['media']} {p['backend']} (fixed: {', '.join(p['fixed']) or 'none'}"
                         f"{level})", final_best=r.best_loss if mode == "multi" else None)
