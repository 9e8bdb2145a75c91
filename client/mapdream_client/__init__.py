"""MapDream robot client: one `step(frame, instruction)` door to a MapDream server (issue 5).

```python
from mapdream_client import ClientConfig, MapDreamClient

with MapDreamClient.over_http("http://127.0.0.1:8000", ClientConfig(robot_id="robot7")) as c:
    result = c.step(rgb, "walk past the sofa and stop at the fridge")  # uint8 (H, W, 3)
    result.actions  # ('MOVE_FORWARD', 'MOVE_FORWARD', 'TURN_LEFT')
```
Nothing here imports torch or the core `mapdream` package (only the simulator source does,
lazily). Zenoh is imported only by `MapDreamClient.over_zenoh`.
"""

from mapdream_client.client import ClientConfig, MapDreamClient
from mapdream_client.results import ACTION_NAMES, MapDreamClientError, StepResult
from mapdream_client.stats import LatencyStats, LatencySummary

__version__ = "0.1.0"
__all__ = [
    "ACTION_NAMES",
    "ClientConfig",
    "LatencyStats",
    "LatencySummary",
    "MapDreamClient",
    "MapDreamClientError",
    "StepResult",
]
