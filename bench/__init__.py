"""bench: a benchmark harness for nonlinear MPC tracking control with input constraints.

Reproduces and extends Kuo & Pongpanyaporn, "Continuous-Time Nonlinear Model
Predictive Tracking Control with Input Constraints Using Feedback
Linearization", Appl. Sci. 12 (2022) 5016.
"""

__version__ = "0.1.0"
