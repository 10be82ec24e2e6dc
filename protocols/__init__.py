"""The shipped scan protocols (``*.toml``): installed as package data, found with importlib.resources."""
