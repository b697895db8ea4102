"""`nabrt serve|up|down|replay|verdicts`: placeholders until issue #6 lands."""

from services.not_yet import register_placeholder


def register(sub) -> None:
    register_placeholder(sub, "serve", 6, "Run one service worker")
    register_placeholder(sub, "up", 6, "Start the router and every service")
    register_placeholder(sub, "down", 6, "Stop a stack started by nabrt up")
    register_placeholder(sub, "replay", 6, "Publish a log as a stream of frames")
    register_placeholder(sub, "verdicts", 6, "Query verdicts of a run")
