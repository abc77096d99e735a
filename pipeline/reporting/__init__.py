"""The study report's parts that stand on their own, for the report stage (pipeline.report) to
assemble: the document model and its Markdown / HTML rendering, results.json's numbers as text,
the plot data and its CSVs, the figures, the patch galleries."""
