import sys

from esther_arm_driver.node import ArmDriverNode
from esther_shared.runtime import main

sys.exit(main(ArmDriverNode))
