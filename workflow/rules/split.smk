rule split:
    """Layer boundaries made cuttable by the finishing tool, and the layers split into pieces with one flat side (paper Sec. 5)."""
    input:
        unpack(stage_rule_inputs("split")),
    output:
        **stage_rule_outputs("split"),
    params:
        **stage_rule_params("split"),
    log:
        stage_log("split"),
    benchmark:
        stage_benchmark("split")
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    conda:
        "../../envs/sssfab.yaml"
    script:
        "../scripts/split.py"
