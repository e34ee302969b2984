"""handover: ergonomics-aware NMPC for aerial human-robot handover on Drake.

Implements Corsini et al., "Nonlinear Model Predictive Control for
Human-Robot Handover with Application to the Aerial Case", IROS 2022.
"""

__version__ = "0.1.0"
