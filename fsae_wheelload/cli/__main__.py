"""`python -m fsae_wheelload.cli ...` is the `fsae-wheelload` entry point."""

import sys

from . import main

sys.exit(main())
