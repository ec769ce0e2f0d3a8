# structural optimization (paper section 1, 4.3): the free parameter groups.
defaults:
  - concept_schema
  - _self_

name: structural
groups: [structural]
