"""The scoop application: granular media (``media``; the containers are ``xsim.containers``), the
virtual depth camera and ring-compass skeleton (``perception``), the paper's piecewise-parabola trajectory
(``trajectory``) and the backend-neutral scoop rollout that counts what was scooped
(``rollout``)."""
