"""The REST service (``gonio serve``): FastAPI over the store, the run engine and the online reconstruction.

``app.create_app`` builds the application; ``service.Service`` holds what it
serves (store, engine, reconstructions, devices, simulators); ``routes`` the
endpoints, ``schemas`` their bodies, ``auth`` the bearer token, ``events``
the server-sent event streams, ``server`` the uvicorn runner.
"""
