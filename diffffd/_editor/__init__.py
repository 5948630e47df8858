"""``diffffd edit``: the interactive editor in the browser (private).

- :mod:`diffffd._editor.cli`: argument parsing and the ``run`` entry (imports nothing heavy).
- :mod:`diffffd._editor.document`: the document (mesh, pose, tags, keys, pins), its undo
  history, and every edit as a validated operation on it.
- :mod:`diffffd._editor.protocol`: validation of the page's messages and the binary frames.
- :mod:`diffffd._editor.server`: the Starlette app (token, Host and Origin checks, static files
  from the package folder only, the WebSocket) and the uvicorn runner.
- ``static/``: the page, plain ES modules (no build step, no CDN).
"""
