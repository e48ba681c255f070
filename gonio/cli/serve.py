"""``gonio serve``: the REST API (FastAPI + uvicorn) over a sample store (:func:`gonio.api.server.serve`)."""

from __future__ import annotations

from pathlib import Path

from . import options
from .options import UsageError


def add_serve(sub):
    p = sub.add_parser(
        "serve", help="run the REST API (FastAPI + uvicorn) over a sample store",
        description="Serve the REST API: register rigs (a port URL or a simulator the service launches), make "
                    "plans, create, start, pause, resume and abort runs, follow their progress and events, and "
                    "download readings, the reconstructed table and renders. On start, runs a dead service left "
                    "running are marked interrupted (POST /runs/ID/resume goes on with them) and simulator "
                    "devices are relaunched. SIGINT or SIGTERM stops gracefully: runs are left interrupted "
                    "(resumable) and the simulators the service launched are stopped.",
        epilog="Auth: POST (and PUT, PATCH, DELETE) need 'Authorization: Bearer TOKEN'; the token is "
               "$GONIO_TOKEN, else the file DB.token next to the store, created (mode 0600) and printed on the "
               "first start. GETs are open. API documentation at /docs, the schema at /openapi.json.")
    p.add_argument("--db", type=Path, required=True, metavar="FILE", help="SQLite sample store (created if new)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=options.port, default=8000, help="port (default 8000; 0: any free port)")
    p.add_argument("--log-level", default="warning", choices=("critical", "error", "warning", "info", "debug"),
                   help="uvicorn's log level (default warning)")
    p.add_argument("--access-log", action="store_true", help="log every request")
    p.add_argument("--materials", type=Path, metavar="DIR",
                   help="folder of MERL .binary tables requests may name as a material or reference "
                        "(default $GONIO_MATERIALS_DIR; unset: built-in and shipped materials only)")
    options.add_method_options(p)
    p.set_defaults(func=cmd_serve)


def cmd_serve(args):
    from ..api.server import serve

    db = Path(args.db)
    if db.is_dir():
        raise UsageError(f"{db}: is a folder; give the store's file name")
    if not db.parent.is_dir():
        raise UsageError(f"{db}: folder {db.parent} does not exist")
    if args.materials is not None and not args.materials.is_dir():
        raise UsageError(f"--materials {args.materials}: not a folder")
    prior = options.method_prior(args)
    try:
        serve(db, host=args.host, port=args.port, log_level=args.log_level, access_log=args.access_log,
              materials_dir=args.materials, prior=prior)
    except OSError as error:
        if error.filename is not None:
            raise
        # a host that does not resolve, a port in use: name where it tried to listen
        raise UsageError(f"cannot listen on {args.host}:{args.port}: {error.strerror or error}") from None
