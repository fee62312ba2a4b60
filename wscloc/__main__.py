"""``python -m wscloc``: the command line, also as torchrun runs it (``torchrun -m wscloc nerf RUN``)."""

import sys

from .cli import main

sys.exit(main())
