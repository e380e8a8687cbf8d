"""The scoop application: containers and media (``containers``, ``media``), the virtual depth
camera and ring-compass skeleton (``perception``), the paper's piecewise-parabola trajectory
(``trajectory``) and the backend-neutral scoop rollout that counts what was scooped
(``rollout``)."""
