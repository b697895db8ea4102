"""`nabrt predictor`: placeholder until issue #4 lands."""

from services.not_yet import register_placeholder


def register(sub) -> None:
    register_placeholder(sub, "predictor", 4, "Train and evaluate the trajectory predictor")
