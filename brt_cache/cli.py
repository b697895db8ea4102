"""`nabrt brt`: placeholder until issue #3 lands."""

from services.not_yet import register_placeholder


def register(sub) -> None:
    register_placeholder(sub, "brt", 3, "Solve, build and inspect BRT caches")
