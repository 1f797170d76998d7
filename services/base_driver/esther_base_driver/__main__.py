"""``python -m esther_base_driver --config FILE``."""

from esther_base_driver.node import BaseDriverNode
from esther_shared.runtime import exit_process, main

exit_process(main(BaseDriverNode))
