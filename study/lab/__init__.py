"""Lab room: the console, tablet and display of a lab session, and what each shows."""
