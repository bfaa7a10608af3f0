rule calibrate:
    """Fit sigma_a and sigma_s' of each measured basis material (Jensen et al. 2001); pass given ones through."""
    input:
        unpack(stage_rule_inputs("calibrate")),
    output:
        **stage_rule_outputs("calibrate"),
    params:
        **stage_rule_params("calibrate"),
    log:
        stage_log("calibrate"),
    benchmark:
        stage_benchmark("calibrate")
    threads: 1
    resources:
        mem_mb=1000,
        runtime=10,
    conda:
        "../../envs/sssfab.yaml"
    script:
        "../scripts/calibrate.py"
