"""``haskond view``: a small web server that shows the robots' poses from MQTT on a page of
plain HTML, canvas and Server-Sent Events (``docs/view.md``).

Modules: :mod:`haskond.view.state` (pure: messages -> rows and page events),
:mod:`haskond.view.server` (HTTP, SSE, MQTT), :mod:`haskond.view.cli` (the command and the
``haskond replay --view`` hook); the page's files are package data in ``static/``.
"""
