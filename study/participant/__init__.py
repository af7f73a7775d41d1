"""Participant room: the join and session pages, the JSON API and the participant flow."""
