"""Trajectory optimisation in simulation: what is optimised (``problem``), CMA-ES (``cmaes``), its
run folder and checkpoints (``run_folder``), its result files (``results``), the fidelity levels
(``fidelity``), the objectives (``objectives``) and the evaluators that run them over a population
(``evaluators``). The studies built on it (Table I, transfer) are in ``xsim.studies``."""
