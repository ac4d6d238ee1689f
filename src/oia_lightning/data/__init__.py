"""Reading, checking, synthesising and serving BDD-OIA data."""
