import sys

from esther_shared.runtime import main
from esther_strategizer.node import StrategizerNode

sys.exit(main(StrategizerNode))
