"""Server and worker processes for the tests, with the test agent registered.

They call the same functions as `beamtune serve` / `beamtune worker` but skip the CLI
package import (which loads torch for other commands) so a test stack starts quickly.
"""

from __future__ import annotations

import sys

from tests.service import toy_agent


def main(argv: list[str]) -> None:
    toy_agent.register()
    from service.settings import get_settings

    settings = get_settings()
    if argv[0] == "serve":
        import uvicorn

        from service.api.app import create_app

        uvicorn.run(create_app(settings), host="127.0.0.1", port=int(argv[1]), log_level="warning", access_log=False)
    elif argv[0] == "worker":
        import os

        from service.worker import run_worker

        run_worker(settings, argv[1].split(","), name=f"{settings.queue_prefix}:{os.getpid()}")
    else:
        raise SystemExit(f"usage: toy_cli serve PORT | worker QUEUES, not {argv}")


if __name__ == "__main__":
    main(sys.argv[1:])
