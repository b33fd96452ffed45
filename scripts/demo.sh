#!/usr/bin/env bash
# Installs dentdb into ./.venv, then runs the main job on generated specimens:
# synthetic CBCT series with fake patient data -> de-identified, segmented, meshed database.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install.sh
dentdb=.venv/bin/dentdb
rm -rf demo
mkdir -p demo

echo "== 1. synthetic CBCT specimens (DICOM + ground truth + manifest)"
$dentdb phantom generate demo/scans --n 4 --kind teeth_on_wax --seed 0

echo "== 2. ingest: read, check geometry, de-identify, segment (HMRF-EM), split teeth, mesh"
$dentdb ingest demo/scans --db demo/db --manifest demo/scans/manifest.csv --jobs 2

echo "== 3. query the catalog"
$dentdb info --db demo/db
$dentdb query --db demo/db 'repair == "pre" and age >= 18' --columns record_id,age,gender,tooth_types,n_teeth

echo "== 4. look at a record"
record=$($dentdb query --db demo/db --format csv --columns record_id | sed -n 2p)
$dentdb render --db demo/db "$record" --out demo/record.png
$dentdb export --db demo/db "$record" --out demo/export --format nrrd --meshes stl
echo "wrote demo/record.png and demo/export/ (NRRD volume and labels, STL meshes for 3D Slicer)"
