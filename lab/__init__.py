"""The prompt lab as a local web page (`cookstate lab`, pip install 'cookstate[lab]'): the page's state over stored
runs (`labstate`), its HTTP server (`server`) and the page itself (`static/`).

May import: `cookstate.plot` and every layer of `cookstate.runtime` below it; Starlette and uvicorn. Never torch.
"""
