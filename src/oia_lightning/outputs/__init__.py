"""What a prediction becomes: records with evidence, renders, charts, the page, the writers."""
