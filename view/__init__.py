"""The live view: a page on 127.0.0.1 that follows a flight (or replays a tlog) in the browser."""
