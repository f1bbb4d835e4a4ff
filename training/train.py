"""Train a neural operator from a script: the same as ``tisim train`` (see ``tisim train --help``).

    python training/train.py --data data/seed-early.zarr --config accurate --out models/accurate
"""

import sys

from tisim.cli import main

if __name__ == "__main__":
    main(["train", *sys.argv[1:]], prog_name="training/train.py")
