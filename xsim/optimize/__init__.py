"""Trajectory optimisation in simulation: what is optimised (``problem``), CMA-ES (``cmaes``), its
run folder and checkpoints (``run_folder``), its result files (``results``), the fidelity levels
(``fidelity``), and the objectives and executors that evaluate a population (``evaluators``). The
studies built on it (Table I, transfer) are in ``xsim.studies``."""
