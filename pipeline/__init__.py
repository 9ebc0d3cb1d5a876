"""Dynamic interferometric baseline measurement for airborne dual-antenna InSAR.

Camera + 3 LEDs + laser range finder per antenna, chained to the POS body frame
(paper eqs 1-5); see docs/ for frames, time and products.
"""

__version__ = "0.1.0"
