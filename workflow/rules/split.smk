rule split:
    """Layer boundaries made cuttable by the finishing tool, and the layers split into pieces with one flat side (paper Sec. 5)."""
    input:
        volume=upstream_output("split", "homogeneous", "volume"),
    output:
        pieces="results/split/{key}/pieces.npz",
        volume="results/split/{key}/volume.npz",
        report="results/split/{key}/split.json",
        plot=report(
            "results/split/{key}/pieces.png",
            caption="../report/split.rst",
            category="Fabrication",
        ),
    params:
        hardware=stage_params("split", "hardware"),
        mill=stage_params("split", "mill"),
    log:
        "logs/split/{key}.log",
    benchmark:
        "benchmarks/split/{key}.tsv"
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    conda:
        "../../envs/sssfab.yaml"
    script:
        "../scripts/split.py"
