"""STAND-IN for the NAVSIM devkit package (tests/navsim_standin/README.md). Not the real devkit.

``API_VERSION`` picks which devkit the stand-in imitates: 1 (navsim v1.1) or 2 (navsim main, 2.x). It is read when
``AbstractAgent`` / ``SceneMetadata`` are looked up, so tests set it, then (re)load the adapter.
"""

STANDIN = True
API_VERSION = 2
