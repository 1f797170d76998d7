from esther_shared.runtime import exit_process, main
from esther_strategizer.node import StrategizerNode

exit_process(main(StrategizerNode))
