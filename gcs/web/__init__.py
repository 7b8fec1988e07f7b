"""The web view: a live page of the swarm (`swarm-gcs run/console --web`, `swarm-gcs watch`) and the replay of a
recorded flight (`swarm-gcs replay`).  See docs/web.md."""


class WebError(Exception):
    """The web view cannot start or a replay cannot be read (bad address, port in use, not a tlog); one line."""
