"""Pydantic v2 schemas of the service APIs, defined once and imported everywhere."""
