"""Helpers shared by the tests (one definition each): import them as ``from helpers.<module> import ...``.

``tests/`` is on ``sys.path`` (pytest's rootdir-relative conftest), so this package needs no install.
"""
