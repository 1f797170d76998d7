from esther_shared.runtime import main
from esther_sim.node import WorldNode

raise SystemExit(main(WorldNode))
