"""HTTP (FastAPI) and zenoh adapters: parse and validate requests, call the service layer, encode responses."""
