#!/usr/bin/env bash
# Installs dentdb into ./.venv, then runs the main job on generated specimens:
# synthetic CBCT series with fake patient data -> de-identified, segmented, meshed database.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install.sh
dentdb=.venv/bin/dentdb
rm -rf demo
mkdir -p demo

echo "== 1. synthetic CBCT specimens (DICOM + ground truth + manifest): extracted molars on wax"
$dentdb phantom generate demo/scans --n 4 --kind teeth_on_wax --tooth mandibular_molar --seed 0
$dentdb phantom preview "$(ls -d demo/scans/*_seed* | head -n 1)" --out demo/phantom.png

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

echo "== 5. the molars as a group: ICP alignment, TPS correspondence, crown height maps"
group='tooth_type == "mandibular_molar"'
$dentdb align --db demo/db --group "$group" --name molars
$dentdb correspond --db demo/db --group "$group" --name molars --alignment molars
$dentdb heightmaps --db demo/db --group "$group" --name crowns --alignment molars --min-height 0

echo "== 6. shape priors: 2D-PCA on the crown height maps, PCA on the corresponded points"
$dentdb prior build --db demo/db --source heightmaps:crowns --method 2dpca --out demo/crowns_2dpca.h5 --figures demo/prior
$dentdb prior info demo/crowns_2dpca.h5
$dentdb prior build --db demo/db --source points:molars --method pca --out demo/molars_pca.h5
$dentdb prior export demo/molars_pca.h5 --format statismo --out demo/molars_statismo.h5

echo "== 7. FE model: molar with PDL and bone, 2 N tipping, FEBio 4.0 deck, independent check"
$dentdb fea export --db demo/db "$record" --tooth 1 --load tipping:2N --out demo/molar.feb --vtu
$dentdb fea solve demo/molar.feb --check | tail -n 2
echo "done: demo/ holds the database, PNGs (phantom, record, prior modes), the .feb deck and VTU files"
