"""Shared by every package: the error hierarchy (``errors``), every range and rate checked once
(``limits``), and safe file I/O: atomic writes, output checks, TOML/JSON readers (``files``).
Standard library only.
"""
