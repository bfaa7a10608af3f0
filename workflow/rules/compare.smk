if COMPARISON is not None:

    rule compare:
        """A sweep's variants side by side: their errors, share out of gamut, run and machining times."""
        input:
            [path for files in COMPARISON["inputs"].values() for path in files.values()],
        output:
            table=COMPARISON["outputs"]["table"],
            markdown=COMPARISON["outputs"]["markdown"],
            plot=report(COMPARISON["outputs"]["plot"], caption="../report/compare.rst", category="Sweep"),
        params:
            variants=COMPARISON["inputs"],
        log:
            f"logs/compare/{COMPARISON['key']}.log",
        benchmark:
            f"benchmarks/compare/{COMPARISON['key']}.tsv"
        threads: 1
        resources:
            mem_mb=1000,
            runtime=10,
        localrule: True
        conda:
            "../../envs/sssfab.yaml"
        script:
            "../scripts/compare.py"
