"""The remote operator's view (thesis Chapter 6): a live 3D viewer in the browser, on viser.

`OperatorViewer` serves a page (viser: three.js in the browser, a websocket from Python) and, with
its `StreamReceiver`, listens for the robot's frame messages on a TCP port: what it draws is what
arrives (the reconstructed coloured cloud of each frame, System 2's boxes from the frame's
annotations), not what the sender holds. Clicking a box sends a `stream.link.Selection` back to the
robot's side (`stream.link.FrameSender.selections`). An NBV episode's snapshots (`EpisodeRecorder`,
`nbv.run_episodes`' ``on_cycle``), sent over the same link, draw the GPIS mesh coloured by variance,
frontier cells, candidate views coloured by utility with the chosen NBV, the base's pose and path,
believed and picked bricks, with a cycle slider for the replay.


    python -m stream.viewer                 # the shared mOSD scans, System 2 boxes, 15 fps
    python -m stream.viewer --demo episode  # a small NBV episode, drawn live

`stream.viewer.testing.BrowserPage` drives the page in headless Chromium (tests, benchmarks).
Needs the ``viewer`` extra (viser; selenium for the browser).

Why viser rather than rerun: the viewer is a Python object in the robot's or the operator's
process (a scene graph set from numpy, updated in place), clicks arrive in Python as rays or
node events (the selection that goes back), a page that reconnects gets the current scene,
and viser exposes its three.js scene to end-to-end tests (what the browser tests read); rerun
logs into its own viewer application (native or wasm), made for recordings more than for a
two-way link.
"""

from stream.link import FrameSender, Selection
from stream.viewer._episode import (
    EpisodeRecorder,
    EpisodeSnapshot,
    draw_snapshot,
    pack_snapshot,
    snapshot,
    unpack_snapshot,
)
from stream.viewer._scene import box_pose
from stream.viewer._viewer import OperatorViewer, StreamReceiver

__all__ = [
    "EpisodeRecorder",
    "EpisodeSnapshot",
    "FrameSender",
    "OperatorViewer",
    "Selection",
    "StreamReceiver",
    "box_pose",
    "draw_snapshot",
    "pack_snapshot",
    "snapshot",
    "unpack_snapshot",
]
