"""QoS presets: named bundles of congestion control and priority for each kind of traffic."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import zenoh


@dataclass(frozen=True)
class QoS:
    """A named bundle of put/get options (congestion control, priority, express)."""

    name: str
    congestion_control: zenoh.CongestionControl
    priority: zenoh.Priority
    express: bool = False

    def kwargs(self) -> dict[str, Any]:
        """Keyword arguments for ``session.put`` / ``declare_publisher`` / ``session.get``."""
        return {
            "congestion_control": self.congestion_control,
            "priority": self.priority,
            "express": self.express,
        }


QOS_STREAM = QoS("stream", zenoh.CongestionControl.BLOCK, zenoh.Priority.DATA)
"""Log streams (frames) and RunControl markers: never dropped (BLOCK), one priority so that
markers stay ordered with the frames they close."""
QOS_CONTROL = QOS_STREAM
QOS_OUTPUT = QoS("output", zenoh.CongestionControl.BLOCK, zenoh.Priority.DATA_HIGH)
"""Stage outputs (plans, predictions, negotiation results): not dropped, ahead of raw frames."""
QOS_VERDICT = QoS("verdict", zenoh.CongestionControl.BLOCK, zenoh.Priority.DATA_HIGH)
"""Verdicts: not dropped."""
QOS_QUERY = QoS("query", zenoh.CongestionControl.BLOCK, zenoh.Priority.INTERACTIVE_HIGH)
"""Lookups and other request/reply traffic: ahead of streams so that latency stays low."""
