rule homogeneous:
    """Map the homogeneous target to the nearest layout of the gamut (paper Sec. 4.1, Eq. 3)."""
    input:
        unpack(stage_rule_inputs("homogeneous")),
    output:
        **stage_rule_outputs("homogeneous"),
    params:
        **stage_rule_params("homogeneous"),
    log:
        stage_log("homogeneous"),
    benchmark:
        stage_benchmark("homogeneous")
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    conda:
        "../../envs/sssfab.yaml"
    script:
        "../scripts/homogeneous.py"
