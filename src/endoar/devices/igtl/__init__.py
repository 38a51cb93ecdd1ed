"""OpenIGTLink in and out: a tracker Source fed by PLUS Server (or any OpenIGTLink server), and senders
that push the scope pose, AR frames, depth maps and annotations to 3D Slicer.

The wire format (headers, CRC64, TRANSFORM / IMAGE / POINT bodies) comes from pyigtl's message classes.
The transport is our own: pyigtl's `OpenIGTLinkClient` / `OpenIGTLinkServer` do not notice a peer that
closes (an empty `recv` is read as "no message"), cannot detect a half-open peer, print tracebacks to
stderr, serve one client at a time, install SIGINT/SIGTERM handlers (which fails off the main thread),
and poll with 10 ms sleeps. Here every connection runs in a background thread, writes into latest-value
slots (`endoar.streams.latest.LatestValue`) and never raises into the pipeline.

Receiving (PLUS Server -> endoar):

    with IGTLTrackerSource("127.0.0.1", 18944, tools=["Stylus", "Reference"]) as source:
        for sample in source:          # TrackingSample; all-MISSING if nothing new within stale_s
            sample.pose("Stylus").tracker_from_tool

Sending (endoar -> 3D Slicer, OpenIGTLinkIF connector in client mode to localhost:18944):

    with IGTLServer(18944) as slicer:
        slicer.send_transform("ScopeToModel", model_from_scope)          # LPS model frame -> RAS
        slicer.send_image("Overlay", rgb_uint8)                          # volume node
        slicer.send_points("Annotations", ["tumour"], points_model_mm)  # markups node

Coordinates: endoar's model frame is LPS, Slicer's world is RAS; `ras_from_lps = diag(-1, -1, 1, 1)`
(its own inverse). Send calls take `space="LPS"` (default: converted to RAS before sending) or
`space="RAS"` (sent unchanged, e.g. raw tracker poses, which have no anatomical axes). Received
transforms are returned unchanged. See docs/slicer.md.

OpenIGTLink carries float32 matrices and point coordinates: a round trip is exact to float32
(relative error <= 6e-8, i.e. <= 3e-5 mm at 500 mm).
"""

from endoar.devices.igtl.messages import (DEFAULT_PORT, RAS_FROM_LPS, image_from_message, points_from_message,
                                          status_from_plus)
from endoar.devices.igtl.receiver import IGTLReceiver, IGTLTrackerSource
from endoar.devices.igtl.sender import IGTLClientSender, IGTLSender, IGTLServer

__all__ = [
    "DEFAULT_PORT",
    "RAS_FROM_LPS",
    "IGTLReceiver",
    "IGTLTrackerSource",
    "IGTLSender",
    "IGTLServer",
    "IGTLClientSender",
    "image_from_message",
    "points_from_message",
    "status_from_plus",
]
