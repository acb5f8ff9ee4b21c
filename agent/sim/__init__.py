"""MAGIC-like fleet simulator: worlds, routes, sensor models and ground truth.

```python
from agent.sim import load_scenario, FleetSimulator
sc = load_scenario("small", seed=0)
sim = FleetSimulator(sc, seed=0)
for robot, reading in sim.run(60.0):     # every robot's readings, merged in stamp order
    ...
sim.ground_truth.pose("r1", 12.3)        # true fleet-frame pose at any stamp
```
See docs/simulator.md.
"""

from agent.sim.fleet import FleetSimulator, GroundTruth
from agent.sim.options import SensorOptions
from agent.sim.scenario import RobotSpec, Scenario
from agent.sim.scenarios import SCENARIOS, load_scenario
from agent.sim.world import World

__all__ = ["FleetSimulator", "GroundTruth", "RobotSpec", "SCENARIOS", "Scenario",
           "SensorOptions", "World", "load_scenario"]
