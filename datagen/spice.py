"""Old home of the SPICE module, now :mod:`stella.io.spice` (below every stage that uses it).

This name is the same module object, kept so that existing scripts and notebooks still import.
"""

import sys

from stella.io import spice as _spice

sys.modules[__name__] = _spice
