# The QC report of every run (docs/cli.md): <output_dir>/report/index.html with PNG figures.
# The figures also enter `snakemake --configfile FLIGHT.yaml --report report.html`, each with its
# own caption: workflow/report/figure.rst picks the figure's title and text (the ones of
# index.html, pipeline.report.FIGURE_TEXT) by the pattern's wildcard {name}.
from pipeline.report import FIGURE_TEXT


rule write_report:
    # every file the report reads, and no other (pipeline.report.write_report is given these;
    # it reads no trajectories.h5, ranges or logs); the calibration is the run context's
    input:
        baseline=OUT / "baseline.h5",
        ant1=WORK / "ant1" / "frames.h5",
        ant2=WORK / "ant2" / "frames.h5",
    output:
        report=report(
            directory(OUT / "report"),
            patterns=["{name}.png"],
            caption="../report/figure.rst",
            category="Quality control",
        ),
    params:
        run_json=RUN_JSON,
        uses=uses("write_report"),
        code=code_of("write_report"),
        # for the captions of `snakemake --report` only (the figure's name without .png)
        captions={name[: -len(".png")]: list(text) for name, text in FIGURE_TEXT.items()},
    # the figures are drawn in parallel: the report is the run's last job, the other cores idle
    threads: 2
    log:
        OUT / "logs" / "write_report.log",
    benchmark:
        OUT / "benchmarks" / "write_report.tsv"
    script:
        "../scripts/write_report.py"
