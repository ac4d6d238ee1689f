"""The OIA network as swappable components."""
