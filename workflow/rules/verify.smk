rule verify:
    """An independent Monte Carlo check of the volume as made: MCX in its voxels at the evaluation's points."""
    input:
        unpack(stage_rule_inputs("verify")),
    output:
        **stage_rule_outputs("verify"),
    params:
        **stage_rule_params("verify"),
    log:
        stage_log("verify"),
    benchmark:
        stage_benchmark("verify")
    threads: 2
    resources:
        mem_mb=4000,
        runtime=30,
    conda:
        "../../envs/sssfab.yaml"
    script:
        "../scripts/verify.py"
