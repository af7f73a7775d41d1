"""Experimenter room: dashboard pages, accounts and the dashboard figures."""
