"""``fpgs-flow init``: a data manifest and a pipeline written for a capture
(:mod:`.project`, from the templates of :mod:`.templates`), choosing the
semantic encoder from what the capture holds. Above the libraries whose
choices it makes (data, semantics)."""
