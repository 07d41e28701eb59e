"""`hrmr experiments`: the paper's tables and figures regenerated from the shipped checkpoints.

specs.py says what each table evaluates (methods, scenarios, episodes, seed); paper.py holds
the paper's numbers to print beside ours; runner.py evaluates with a result cache; report.py
writes the Markdown sections of docs/results.md, the figures and the raw JSON.
"""
