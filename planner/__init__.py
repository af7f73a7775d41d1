"""Property-based planning of key-element sequences (the first stage of propcomm)."""
