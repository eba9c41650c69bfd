# scan3dmm workflow: raw head scans -> cleaned -> landmarked -> wrapped -> part-based 3DMM,
# plus rig transfer and ILSCM map editing. Rules are thin: each calls a `scan3dmm` subcommand.
# Run:  snakemake --cores 2 --keep-going --scheduler greedy   (demo build, config/config.yaml;
#       greedy: the default ILP scheduler cost ~450 s CPU of a 40-scan build)
#       snakemake --cores 2 --configfile my.yaml    (your scans: input.manifest or input.folder)
import glob
from snakemake.utils import validate

configfile: "config/config.yaml"

# Each stage validates (and fills defaults for) its own config section.
for _schema in sorted(glob.glob(os.path.join(workflow.basedir, "config/schema/*.schema.json"))):
    validate(config, _schema)

ALL_TARGETS = []   # each stage appends the files `snakemake` builds by default


def has_rule(name):
    """True once a rule of that name is defined (stages guard their default targets with it, so a
    stage whose upstream is not part of this build does not break the DAG)."""
    return name in workflow._rules

include: "pipeline/workflow/common.smk"      # scan list, output layout, logs
include: "pipeline/workflow/data.smk"        # demo-data: synthetic raw scans + ground truth
include: "pipeline/workflow/clean.smk"       # clean: defects, units -> mm, QA, report
include: "pipeline/workflow/landmarks.smk"   # views, landmarks, align
include: "pipeline/workflow/wrap.smk"        # wrap, texture, stabilize
include: "pipeline/workflow/model.smk"       # parts, pca, select_eigenvectors, blending
include: "pipeline/workflow/measure.smk"     # anthropometric measurements: bind, select, edit
include: "pipeline/workflow/mapping.smk"     # map_edit (ILSCM)
include: "pipeline/workflow/rig.smk"         # rig_transfer
include: "pipeline/workflow/export.smk"      # export_head: animation-ready head GLBs
include: "pipeline/workflow/editor.smk"      # editor: browser face editor of the model GLBs
include: "pipeline/workflow/qa.smk"          # qa_summary: QA table of every scan + index page (last)


rule all:
    default_target: True
    input:
        ALL_TARGETS,
