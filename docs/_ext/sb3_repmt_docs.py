"""Local Sphinx extension of the sb3-repmt documentation (loaded by ``docs/conf.py``).

It shows the type variables of our signatures as what they stand for, makes the Markdown
files of ``docs/results/`` other than the READMEs standalone pages, and keeps a table cell's
``mean ± std`` on one line. (An event handler, not a
``typehints_formatter`` setting: Sphinx warns about a function in its configuration, which it
cannot cache.)
"""

from __future__ import annotations

from docutils import nodes
from sphinx.application import Sphinx

RESULTS = "results/"


# The type variables of our signatures, and what the documentation shows in their place.
TYPE_VARIABLES = {
    # RepresentationSAC's methods that return the model itself (learn, load, fine_tune, ...).
    "SelfRepresentationSAC": ":py:data:`~typing.Self`",
    # sb3_repmt.fine_tune takes and returns any SB3 off-policy model.
    "ModelT": ":py:class:`~stable_baselines3.common.off_policy_algorithm.OffPolicyAlgorithm`",
}


def type_variables(
    app: Sphinx, what: str, name: str, obj: object, options: object, lines: list[str]
) -> None:
    """Replace a :type: or :rtype: field that names one of TYPE_VARIABLES by what it stands for.

    sphinx-autodoc-typehints would show ``SelfRepresentationSAC`` (a name users never see) or
    the ``TypeVar(...)`` call itself.
    """
    for i, line in enumerate(lines):
        if not line.startswith((":type ", ":rtype:")):
            continue
        for variable, shown in TYPE_VARIABLES.items():
            if variable in line:
                field = line[: line.index(":", 1) + 1]
                lines[i] = f"{field} {shown}"


def results_fragment(app: Sphinx, docname: str, source: list[str]) -> None:
    """Make the Markdown files of docs/results/ other than the READMEs orphan pages with a title.

    Every ``docs/results/**/README.md`` is a page of the site (the hidden toctree of
    ``results_index.md``). The other Markdown files there are fragments that a README links to:
    a folder's ``table.md`` (written by ``sb3-repmt report``, which starts at a second-level
    heading or with the table itself) and similar notes. They become pages too, so that those
    links resolve, but outside any toctree (``orphan``) and, when they have no first-level
    heading, with their path as the title. Only the text Sphinx reads changes; the files stay as
    they are.
    """
    if not docname.startswith(RESULTS) or docname.endswith("/README"):
        return
    text = source[0]
    first = next((line for line in text.splitlines() if line.startswith("#")), "")
    title = "" if first.startswith("# ") else f"# {docname[len(RESULTS) :]}.md\n\n"
    source[0] = f"---\norphan: true\n---\n{title}{text}"


def unbroken_spread(app: Sphinx, doctree: nodes.document, docname: str) -> None:
    """Join ``mean ± std`` in table cells with no-break spaces.

    A wide table (Table 1 has ten columns) squeezes its columns, and the browser breaks a cell
    such as ``100.0 ± 0.0`` at its spaces, one number per line. Without those breaks the table
    keeps its numbers whole and scrolls sideways in its frame when it is wider than the page.
    """
    for entry in doctree.findall(nodes.entry):
        for text in list(entry.findall(nodes.Text)):
            if " ± " in text:
                text.parent.replace(text, nodes.Text(str(text).replace(" ± ", "\u00a0±\u00a0")))


def setup(app: Sphinx) -> dict[str, object]:
    app.connect("source-read", results_fragment)
    app.connect("doctree-resolved", unbroken_spread)
    # After sphinx-autodoc-typehints (priority 500) has written the :type: and :rtype: fields.
    app.connect("autodoc-process-docstring", type_variables, priority=900)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
