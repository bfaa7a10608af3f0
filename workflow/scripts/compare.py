"""Stage compare: a sweep's variants side by side (one table, one plot)."""

from sssfab import comparison, logs, render

logs.to_file(snakemake.log[0])
rows = comparison.comparison_rows(snakemake.params.variants)
comparison.write_csv(snakemake.output.table, rows)
comparison.write_markdown(snakemake.output.markdown, rows)
render.plot_comparison(rows, snakemake.output.plot)
