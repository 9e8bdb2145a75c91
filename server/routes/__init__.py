"""HTTP routes: one `APIRouter` per concern; `http_app.create_app` assembles them."""
