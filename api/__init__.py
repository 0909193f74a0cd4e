"""HTTP (FastAPI) and zenoh adapters: validate requests, call the service layer, encode replies."""
