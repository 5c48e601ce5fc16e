#!/usr/bin/env bash
# Rebuild the editor's browser bundle, static/app.js (three.js + the app, minified), from
# frontend/. Needs Node.js and npm at build time only; the built bundle is committed, so running
# the editor needs neither.
set -euo pipefail
cd "$(dirname "$0")/frontend"
npm ci --no-audit --no-fund --ignore-scripts
npm run build
