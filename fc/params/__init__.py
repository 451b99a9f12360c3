"""The typed parameter tables (table.py) and the store that names them (store.py)."""
