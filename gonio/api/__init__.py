"""The REST service (``gonio serve``): FastAPI over the store, the run engine and the online reconstruction.

``app.create_app`` builds the application; ``service.Service`` holds what it
serves, with ``devices`` (ports and the simulators it owns),
``reconstructions`` (each run's online reconstruction) and ``outputs`` (the
files it sends); ``errors`` the refusals it answers with a status.
``routes`` and ``dashboard`` are the endpoints, ``deps`` the dependencies
they share, ``schemas`` their bodies, ``auth`` the bearer token, ``events``
the server-sent event streams, ``server`` the uvicorn runner.
"""
