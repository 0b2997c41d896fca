"""Tests of xvo.eval (a package so that its conftest does not shadow tests/conftest.py)."""
