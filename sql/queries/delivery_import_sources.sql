-- delivery_import_sources: the sources a region's imports recorded (map_versions.note), the latest first
-- (mapstore.delivery looks among them for the one a renamed delivery continues).
SELECT note FROM map_versions
WHERE region = $region AND kind = 'import' AND note IS NOT NULL AND note <> ''
GROUP BY note
ORDER BY max(version) DESC;
