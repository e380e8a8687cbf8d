"""Trajectory optimisation in simulation: CMA-ES with checkpoints, the Table I ablation and the
cross-backend transfer matrix (``cmaes``), and the objectives and executors that evaluate a
population (``evaluators``)."""
