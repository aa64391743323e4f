"""STELLA: crater-based navigation for lunar mapping orbiters.

Sub-packages
------------
geometry
    The pure numerical core (numpy/scipy only) shared by every stage.
"""

__version__ = "0.1.0"
