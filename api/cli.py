"""The `mollsvc` entry point: the domain's commands plus `serve` (this layer's).

`mollsvc serve` runs the HTTP API with an in-process job consumer on the embedded defaults
(SQLite in the data dir, the bundled sample scene registered, zenoh off unless --zenoh);
with MOLLSVC_EMBEDDED_WORKER=false it only queues jobs for `mollsvc worker` processes.
"""

from __future__ import annotations

import argparse
import ipaddress
import socket
import sys
from collections.abc import Sequence

from mollsvc import cli as domain_cli
from mollsvc.cli import UsageError
from workers.cli import add_job_commands


def is_loopback(host: str) -> bool:
    """True if `host` resolves only to loopback addresses."""
    try:
        infos = socket.getaddrinfo(host, None)
    except OSError:
        return False
    return all(ipaddress.ip_address(info[4][0]).is_loopback for info in infos)


def check_bind(host: str, has_tokens: bool) -> None:
    """Refuse to serve beyond loopback without access control."""
    if not has_tokens and not is_loopback(host):
        raise UsageError(
            f"refusing to bind to {host}: no tokens are configured (MOLLSVC_TOKENS), so the "
            "server may only listen on loopback (127.0.0.1, ::1, localhost)"
        )


def _cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from api.app import create_app
    from api.settings import Settings

    overrides = {"data_dir": args.data_dir, "cache_mb": args.cache_mb}
    if args.database_url:
        overrides["database_url"] = args.database_url
    for key in ("host", "port"):
        if getattr(args, key) is not None:
            overrides[key] = getattr(args, key)
    if args.zenoh:
        overrides["zenoh"] = True
    settings = Settings(**overrides)
    check_bind(settings.host, bool(settings.tokens))
    app = create_app(settings)
    host = f"[{settings.host}]" if ":" in settings.host else settings.host
    print(
        f"mollsvc serving on http://{host}:{settings.port}/ — map viewer: "
        f"http://{host}:{settings.port}/map — API docs: http://{host}:{settings.port}/docs",
        flush=True,
    )
    uvicorn.run(app, host=settings.host, port=settings.port, log_level="warning")
    return 0


def add_serve_command(
    commands: argparse._SubParsersAction, common: argparse.ArgumentParser
) -> None:
    p = commands.add_parser("serve", parents=[common], help="run the HTTP API (and zenoh bridge)")
    p.add_argument("--host", help="bind address (env MOLLSVC_HOST, default 127.0.0.1)")
    p.add_argument("--port", type=int, help="port (env MOLLSVC_PORT, default 8000)")
    p.add_argument("--zenoh", action="store_true", help="also run the zenoh bridge")
    p.set_defaults(func=_cmd_serve)


def add_demo(commands: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    from api.demo import add_demo_command

    add_demo_command(commands, common)


def main(argv: Sequence[str] | None = None) -> int:
    return domain_cli.main(argv, extra=[add_serve_command, add_job_commands, add_demo])


if __name__ == "__main__":
    sys.exit(main())
