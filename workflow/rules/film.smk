rule film:
    """The texture as an ink image for the transparent film, from the measured ink transmission (paper Sec. 5)."""
    input:
        unpack(stage_rule_inputs("film")),
    output:
        **stage_rule_outputs("film"),
    params:
        **stage_rule_params("film"),
    log:
        stage_log("film"),
    benchmark:
        stage_benchmark("film")
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    conda:
        "../../envs/sssfab.yaml"
    script:
        "../scripts/film.py"
