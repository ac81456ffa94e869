"""Per-link statistics as Prometheus text lines (the daemon's ``/metrics`` adds them).

Names (stable; the label ``link`` is the link's URL, ``role`` is ``fleet`` or ``forward``):
``fgwp_link_frames_total`` (MAVLink frames decoded from it), ``fgwp_link_rx_bytes_total``,
``fgwp_link_tx_frames_total``, ``fgwp_link_tx_bytes_total``, ``fgwp_link_errors_total``,
``fgwp_link_reconnects_total``, ``fgwp_link_tx_dropped_total``, ``fgwp_link_duplicates_total``
(frames already heard over another link) and ``fgwp_link_up`` (connected stream peers, or 1 for
UDP); ``fgwp_link_events_total{event=...}`` counts what is not a drop: a vehicle ``moved`` to a new
address, a ``link_down``, a frame from a forward endpoint ``forwarded_in`` to the fleet, an
``alarm_suppressed``.
"""

from __future__ import annotations

from .link import MavLink

_NAMES = (
    ("frames", "frames"),
    ("rx_bytes", "rx_bytes"),
    ("tx_frames", "tx_frames"),
    ("tx_bytes", "tx_bytes"),
    ("errors", "errors"),
    ("reconnects", "reconnects"),
    ("tx_dropped", "dropped_tx"),
    ("duplicates", "duplicates"),
)


LINK_EVENTS = (
    "moved",
    "link_down",
    "forwarded_in",
    "alarm_suppressed",
)  # MavLink.counters keys, not drops


def _label(text: str) -> str:
    return text.replace("\\", "\\\\").replace('"', '\\"')


def link_metrics_lines(link: MavLink) -> list[str]:
    """``# TYPE`` and sample lines for every link of ``link``."""
    lines: list[str] = []
    for metric, _ in _NAMES:
        lines.append(f"# TYPE fgwp_link_{metric}_total counter")
        for info in link.links.values():
            st = info.stats
            value = (
                info.frames
                if metric == "frames"
                else info.duplicates
                if metric == "duplicates"
                else getattr(st, dict(_NAMES)[metric])
            )
            role = "forward" if info.forward else "fleet"
            lines.append(
                f'fgwp_link_{metric}_total{{link="{_label(info.name)}",role="{role}"}} {value}'
            )
    lines.append("# TYPE fgwp_link_events_total counter")
    for event in LINK_EVENTS:
        lines.append(f'fgwp_link_events_total{{event="{event}"}} {link.counters[event]}')
    lines.append("# TYPE fgwp_link_up gauge")
    for info in link.links.values():
        url = info.transport.url
        up = len(info.up_peers) if url is not None and url.is_stream else 1
        lines.append(
            f'fgwp_link_up{{link="{_label(info.name)}",'
            f'role="{"forward" if info.forward else "fleet"}"}} {up}'
        )
    return lines
