# buf lint (STANDARD rules) over the floorloc.v1 API: `buf lint` from this folder.
version: v2
lint:
  use:
    - STANDARD
breaking:
  use:
    - FILE
