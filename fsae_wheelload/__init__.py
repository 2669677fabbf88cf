"""fsae-wheelload: live per-wheel vertical load from CAN."""
__version__ = "0.1.0"
