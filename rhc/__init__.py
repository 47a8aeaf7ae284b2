"""rhc: receding horizon control of uncertain systems (the control library).

This package never imports the harness or a physics engine.
"""

__version__ = "0.1.0"
