"""`nabrt router`: placeholder until issue #2 lands."""

from services.not_yet import register_placeholder


def register(sub) -> None:
    register_placeholder(sub, "router", 2, "Run a Zenoh router (embedded, no zenohd needed)")
