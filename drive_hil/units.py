"""Unit conversions used on both sides of the wire."""

import math

TWO_PI = 2.0 * math.pi
#: rad/s per rpm
RPM = TWO_PI / 60.0
