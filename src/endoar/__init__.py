"""endoar: augmented-reality surgical guidance for transnasal endoscopy.

Layers (see docs/conventions.md and DESIGN.md): geometry -> calibration, registration -> ... -> cli.
`import endoar` stays light: no torch, no GUI, no device SDK.
"""

import logging

__version__ = "0.1.0"

logging.getLogger(__name__).addHandler(logging.NullHandler())
