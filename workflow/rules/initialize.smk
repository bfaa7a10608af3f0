rule initialize:
    """The initial volume: per pixel the homogeneous fit of its profile mapped by the gamut (paper Sec. 4.2)."""
    input:
        unpack(stage_rule_inputs("initialize")),
    output:
        **stage_rule_outputs("initialize"),
    params:
        **stage_rule_params("initialize"),
    log:
        stage_log("initialize"),
    benchmark:
        stage_benchmark("initialize")
    threads: 2
    resources:
        mem_mb=4000,
        runtime=20,
    conda:
        "../../envs/sssfab.yaml"
    script:
        "../scripts/initialize.py"
