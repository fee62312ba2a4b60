"""Command registration; filled in by the module's owner."""


def register(sub) -> None:  # replaced as the module is implemented
    pass
