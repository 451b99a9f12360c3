"""Quaternion math that both processes use (Hamilton, scalar first, body to world)."""
