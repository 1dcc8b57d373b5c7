"""Typed httpx clients of the services; the only way one service calls another."""
