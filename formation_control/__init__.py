"""formation_control: leader–follower formations of unicycle robots (DIT-SMC + NDOB)."""

from pathlib import Path

# The directory that holds this package (and sim_nodes): the repository root in a checkout,
# site-packages when installed. Child processes get it first on PYTHONPATH, so that the nodes
# a tool starts run the same code as the tool.
SOURCE_ROOT = Path(__file__).resolve().parent.parent
