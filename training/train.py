"""Train the DeepONet from a script: the same as ``tisim train`` (see ``tisim train --help``).

    python training/train.py --data data/seed.zarr --config light --out models/light
"""

import sys

from tisim.cli import main

if __name__ == "__main__":
    main(["train", *sys.argv[1:]], prog_name="training/train.py")
