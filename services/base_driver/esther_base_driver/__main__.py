"""``python -m esther_base_driver --config FILE``."""

import sys

from esther_base_driver.node import BaseDriverNode
from esther_shared.runtime import main

sys.exit(main(BaseDriverNode))
