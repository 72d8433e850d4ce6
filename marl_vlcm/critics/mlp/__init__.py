"""The learned centralized critic: an MLP on the global state."""
