"""The Zenoh key expressions of MapDream: the whole contract between robots and servers.

Payloads are serialized `mapdream.v1` protos (protos/mapdream/v1/mapdream.proto), except
the BEV, which is the raw PNG. The client package copies these strings; docs/server.md
("Zenoh") documents them. A robot id is one key chunk: 1-128 letters, digits and `. _ : -`
(no `/`, no wildcard, no leading `@`), and not one of the reserved chunks `server`, `admin`.

| key | kind | payload |
|---|---|---|
| `mapdream/<robot_id>/step` | queryable (server) | query `StepRequest`, reply `StepReply` |
| `mapdream/<robot_id>/frames` | robot publishes | `StepRequest` |
| `mapdream/<robot_id>/actions` | server publishes | `StepReply` (answer to each frames message) |
| `mapdream/<robot_id>/bev` | server publishes | PNG bytes of the response's BEV, if any |
| `mapdream/server/info` | queryable (server) | reply `ServerInfo` |
| `mapdream/admin/checkpoint` | admin publishes | `CheckpointAnnouncement` |
| `mapdream/admin/checkpoint/result` | server publishes | `CheckpointResult` |
| `mapdream/server/<server_id>` | liveliness token | (none) |
"""

from __future__ import annotations

import re

ROOT = "mapdream"
STEP_ALL = f"{ROOT}/*/step"  # the server's step queryable
FRAMES_ALL = f"{ROOT}/*/frames"  # the server's frames subscriber
INFO = f"{ROOT}/server/info"  # ServerInfo queryable
ADMIN_CHECKPOINT = f"{ROOT}/admin/checkpoint"  # CheckpointAnnouncement subscriber
ADMIN_CHECKPOINT_RESULT = f"{ROOT}/admin/checkpoint/result"  # CheckpointResult
SERVER_TOKENS = f"{ROOT}/server/*"  # liveliness: every server's token
RESERVED_CHUNKS = ("server", "admin")  # second chunks that are not robots
ROBOT_ID_PATTERN = re.compile(r"^[A-Za-z0-9._:-]{1,128}$")
ROBOT_ID_RULE = "1-128 letters, digits and . _ : - (not server or admin)"  # for messages
PROTOBUF_ENCODING = "application/protobuf"
PNG_ENCODING = "image/png"


def valid_robot_id(robot_id: str) -> bool:
    """Whether `robot_id` can stand as the robot chunk of a MapDream key expression.

    The one robot-id rule of both transports: HTTP requests' `robot_id` obeys it too, so a
    robot can move between HTTP and Zenoh under the same id.
    """
    return bool(ROBOT_ID_PATTERN.match(robot_id)) and robot_id not in RESERVED_CHUNKS


def step_key(robot_id: str) -> str:
    """`mapdream/<robot_id>/step`: the robot's request/response step."""
    return f"{ROOT}/{robot_id}/step"


def frames_key(robot_id: str) -> str:
    """`mapdream/<robot_id>/frames`: where the robot publishes its `StepRequest`s."""
    return f"{ROOT}/{robot_id}/frames"


def actions_key(robot_id: str) -> str:
    """`mapdream/<robot_id>/actions`: where the server publishes the `StepReply`s."""
    return f"{ROOT}/{robot_id}/actions"


def bev_key(robot_id: str) -> str:
    """`mapdream/<robot_id>/bev`: where the server publishes the BEV PNGs."""
    return f"{ROOT}/{robot_id}/bev"


def server_token_key(server_id: str) -> str:
    """`mapdream/server/<server_id>`: the liveliness token of one server."""
    return f"{ROOT}/server/{server_id}"


def robot_chunk(key_expr: str) -> str:
    """The second chunk of `mapdream/<robot_id>/<leaf>` as given (check it with valid_robot_id)."""
    parts = key_expr.split("/")
    return parts[1] if len(parts) == 3 and parts[0] == ROOT else ""
