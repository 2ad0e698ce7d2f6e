"""nmpc_khepera: pose estimation and predictive / flatness-based control of a Khepera robot.

One CasADi unicycle model (:mod:`nmpc_khepera.model`) feeds every controller;
problems (:mod:`nmpc_khepera.problem`) describe runs; :mod:`nmpc_khepera.loop`
closes the loop; :mod:`nmpc_khepera.cli` is the ``nmpc-khepera`` command.
"""

__version__ = "0.1.0"
