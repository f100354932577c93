"""The user commands, one module each with a ``main(argv=None)``: run as ``python scripts/NAME.py``
from a checkout, or through the console scripts of ``pyproject.toml`` (``ssp-generate``, ...)."""
