rule film:
    """The texture as an ink image for the transparent film, from the measured ink transmission (paper Sec. 5)."""
    input:
        texture=lambda wildcards: stage_params("film", "film")(wildcards)["texture"],
        calibration=lambda wildcards: stage_params("film", "film")(wildcards)["ink_calibration"],
    output:
        image="results/film/{key}/film.png",
        report="results/film/{key}/film.json",
    params:
        film=stage_params("film", "film"),
        hardware=stage_params("film", "hardware"),
    log:
        "logs/film/{key}.log",
    benchmark:
        "benchmarks/film/{key}.tsv"
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    conda:
        "../../envs/sssfab.yaml"
    script:
        "../scripts/film.py"
