"""Train the DeepONet from a script: the same as ``tisim train`` (see ``tisim train --help``).

    python training/train.py --data data/seed.zarr --config light --out models/light
"""

from tisim.cli import train

if __name__ == "__main__":
    train()
