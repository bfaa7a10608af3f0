rule gamut:
    """The layouts the hardware can make of the materials, clustered (paper Sec. 4.1), and the gamut map (Figure 4)."""
    input:
        materials=upstream_output("gamut", "calibrate", "materials"),
    output:
        gamut="results/gamut/{key}/gamut.npz",
        map_data="results/gamut/{key}/gamut_map.npz",
        map_plot=report(
            "results/gamut/{key}/gamut_map.png",
            caption="../report/gamut_map.rst",
            category="Gamut",
        ),
    params:
        hardware=stage_params("gamut", "hardware"),
        gamut=stage_params("gamut", "gamut"),
        seed=stage_params("gamut", "seed"),
    log:
        "logs/gamut/{key}.log",
    benchmark:
        "benchmarks/gamut/{key}.tsv"
    threads: 2
    resources:
        mem_mb=4000,
        runtime=30,
    conda:
        "../../envs/sssfab.yaml"
    script:
        "../scripts/gamut.py"
