"""`python -m distill ...` runs the `distill` command line (torchrun: `python -m torch.distributed.run ... -m distill
train CONFIG`)."""
import sys

from .cli import main

sys.exit(main())
