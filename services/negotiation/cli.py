"""`nabrt negotiation`: placeholder until issue #5 lands."""

from services.not_yet import register_placeholder


def register(sub) -> None:
    register_placeholder(sub, "negotiation", 5, "Fit and inspect the negotiation model")
