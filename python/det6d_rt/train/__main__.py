"""``python -m det6d_rt.train …`` = ``det6d-train …`` (also what ``torchrun -m`` starts)."""

import sys

from .cli import main

sys.exit(main())
