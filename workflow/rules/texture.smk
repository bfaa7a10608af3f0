rule texture:
    """The colour texture of the top film, iterated with the volume (paper Sec. 3, Eq. 4)."""
    input:
        unpack(stage_rule_inputs("texture")),
    output:
        **stage_rule_outputs("texture"),
    params:
        **stage_rule_params("texture"),
    log:
        stage_log("texture"),
    benchmark:
        stage_benchmark("texture")
    threads: 2
    resources:
        mem_mb=8000,
        runtime=240,
    conda:
        "../../envs/sssfab.yaml"
    script:
        "../scripts/texture.py"
