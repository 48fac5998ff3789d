"""The file formats: the scenario schema, the sweep schema and the YAML loader with line numbers.

Plain, serializable descriptions (pydantic); nothing here computes the method (docs/method.md).
"""
