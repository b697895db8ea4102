"""`nabrt eval|demo`: placeholders until issue #7 lands."""

from services.not_yet import register_placeholder


def register(sub) -> None:
    register_placeholder(sub, "eval", 7, "Run the paper's experiment on logs and write a report")
    register_placeholder(sub, "demo", 7, "Build a small cache, start the stack, replay a real log")
