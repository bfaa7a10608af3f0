rule optimize:
    """The layer depths optimised by diffusion against the target, materials fixed (paper Sec. 4.2, Table 1)."""
    input:
        unpack(stage_rule_inputs("optimize")),
    output:
        **stage_rule_outputs("optimize"),
    params:
        **stage_rule_params("optimize"),
    log:
        stage_log("optimize"),
    benchmark:
        stage_benchmark("optimize")
    threads: 2
    resources:
        mem_mb=8000,
        runtime=240,
    conda:
        "../../envs/sssfab.yaml"
    script:
        "../scripts/optimize.py"
