"""Shared floor of all four packages: method constants, versioned files, instance, CLI root."""
