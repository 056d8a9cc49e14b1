"""What ``travmap monitor --web/--foxglove`` serves: the live page and the Foxglove bridge.

``live`` (the reconstructed map and everything shown beside it), ``server``
(the page: HTTP + WebSocket), ``static/`` (the page itself, package data),
``foxglove_bridge`` (foxglove-sdk's server and the layout), ``chromium``
(headless Chromium over DevTools, for tests and ``travmap bench live``).
"""
