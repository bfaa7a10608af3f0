rule sample:
    """A built-in heterogeneous target from procedural maps of measured materials, in SubEdit form (sssfab.samples)."""
    input:
        unpack(stage_rule_inputs("sample")),
    output:
        **stage_rule_outputs("sample"),
    params:
        **stage_rule_params("sample"),
    log:
        stage_log("sample"),
    benchmark:
        stage_benchmark("sample")
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    conda:
        "../../envs/sssfab.yaml"
    script:
        "../scripts/sample.py"
