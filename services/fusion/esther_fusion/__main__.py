from esther_fusion.node import FusionNode
from esther_shared.runtime import exit_process, main

exit_process(main(FusionNode))
