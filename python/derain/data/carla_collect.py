"""Placeholder replaced below."""


class CarlaUnavailable(RuntimeError):
    pass


def collect(**kw):
    raise CarlaUnavailable("not yet")
