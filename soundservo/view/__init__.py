"""Live view: serve what a command writes to its log, as it writes it, to Foxglove over a WebSocket.

`LiveView` (server.py) is a Foxglove WebSocket server (foxglove-sdk, the optional extra
`soundservo[view]`) fed through a bounded queue by a publishing thread, so serving never delays the
control loop; `ViewTee` (tee.py) wraps a `LogWriter` so that everything written to the log is also
offered to the view, with the log's schemas (the shipped `.msg` files), CDR bytes and log times;
`replay` (replay.py) serves a finished log at its real pace.
"""

from soundservo.view.server import LiveView, ViewAddress, parse_address
from soundservo.view.tee import ViewTee

__all__ = ["LiveView", "ViewAddress", "ViewTee", "parse_address"]
