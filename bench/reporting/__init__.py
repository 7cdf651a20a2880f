"""`bench report`: tables from run dirs.

load reads the run dirs, labels names a row per policy and configuration, aggregate turns rows
into tables (and per-task / per-variant groups, and the failure breakdown), markdown and records
print them, compare and reference add the paired comparison and the paper's rows, html and plots
make the self-contained page of the same numbers; render (``render.render``) puts these together
for the CLI.
"""
