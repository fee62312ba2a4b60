"""`wscloc run`: every stage in order (filled in as stages land)."""


def register(sub) -> None:
    pass
