import sys

from esther_fusion.node import FusionNode
from esther_shared.runtime import main

sys.exit(main(FusionNode))
