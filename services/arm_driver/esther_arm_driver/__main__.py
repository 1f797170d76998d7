from esther_arm_driver.node import ArmDriverNode
from esther_shared.runtime import exit_process, main

exit_process(main(ArmDriverNode))
