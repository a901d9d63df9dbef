"""The project's own scripts (not shipped in the wheel): the docs' results (:mod:`scripts.results`)
and the MkDocs hooks that render the generated parts of the docs (:mod:`scripts.docs_hooks`)."""
