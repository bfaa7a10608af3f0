rule gamut:
    """The layouts the hardware can make of the materials, clustered (paper Sec. 4.1), and the gamut map (Figure 4)."""
    input:
        unpack(stage_rule_inputs("gamut")),
    output:
        **stage_rule_outputs("gamut"),
    params:
        **stage_rule_params("gamut"),
    log:
        stage_log("gamut"),
    benchmark:
        stage_benchmark("gamut")
    threads: 2
    resources:
        mem_mb=4000,
        runtime=30,
    conda:
        "../../envs/sssfab.yaml"
    script:
        "../scripts/gamut.py"
